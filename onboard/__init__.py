"""Onboard runtime of the leader-steered rigid-formation fleet (FT-PPC)."""

__version__ = "0.1.0"
