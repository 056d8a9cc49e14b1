"""Persistent stores of the service (file I/O behind the kernels' protocols)."""
