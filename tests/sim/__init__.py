"""Tests of the simulator's stages and the pipeline."""
