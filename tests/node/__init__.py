"""Tests of the virtual depth camera and its client."""
