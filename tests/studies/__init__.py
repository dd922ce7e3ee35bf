"""Tests of the noise study and the stereo evaluation."""
