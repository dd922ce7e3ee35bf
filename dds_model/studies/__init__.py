"""Studies above the node: the noise study, the stereo evaluation and the benchmark."""
