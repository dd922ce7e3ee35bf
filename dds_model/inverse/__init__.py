"""Inverse problems through the simulator (paper 4.3): dds optimize's tasks."""
