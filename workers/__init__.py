"""travmap workers: pure numeric kernels, perception backends and the simulator.

Nothing in here opens a socket, a file or an event loop below ``perception/``
and ``sim/``; orchestration lives in :mod:`service`.
"""
