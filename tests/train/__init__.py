"""Tests of dds train."""
