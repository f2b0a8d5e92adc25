"""Threshold tuning from labelled scenes."""
