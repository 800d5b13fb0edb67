"""Comma2k19 to trustworthy result tables for DCG and DRIVE concept-bottleneck driving models."""

__version__ = "0.1.0"
