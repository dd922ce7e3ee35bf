"""Tests of dds diagnose."""
