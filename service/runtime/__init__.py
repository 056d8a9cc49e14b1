"""The service's runtime plumbing, apart from its domain modules and runners.

The bus (Zenoh sessions, puts, keys), configuration, the pose buffer and its
clock-jump detector, the event loop's lag gauge, rate-limited logging and the
child processes a command starts. Nothing here knows about maps or friction:
``service``'s domain modules (pipelines, perception, fleet, web, ros2, ...)
build on it, never the other way round.
"""
