"""Tests of the file schemas and the parameter table."""
