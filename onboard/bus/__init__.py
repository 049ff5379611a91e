"""Zenoh neighbour-state bus (imperative shell)."""
