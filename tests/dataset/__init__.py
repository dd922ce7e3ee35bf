"""Tests of dds render-dataset."""
