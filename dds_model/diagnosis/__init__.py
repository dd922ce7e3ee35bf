"""Diagnosis: what the simulation gets wrong against measured data, and which model extension explains it."""
