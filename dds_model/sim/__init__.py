"""The simulator's stages (pattern, scene, capture, references, matching and its fused kernels, post-process,
extensions) and the pipeline that orders them."""
