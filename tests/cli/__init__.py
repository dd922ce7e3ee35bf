"""Tests of the dds command."""
