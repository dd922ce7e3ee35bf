"""Tests of dds optimize."""
