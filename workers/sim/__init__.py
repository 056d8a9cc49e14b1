"""The simulated arena: a scene of wedge ramps on a ground plane, a robot driving a path,
and an RGB-D camera and a LiDAR rendered by vectorised numpy ray casting.

Modules: :mod:`~workers.sim.scene` (file format, validation, ``paper_arena()``),
:mod:`~workers.sim.terrain` (the analytic surface), :mod:`~workers.sim.raycast`
(fast kernels and their reference), :mod:`~workers.sim.sensors` (camera and LiDAR
models), :mod:`~workers.sim.trajectory`, :mod:`~workers.sim.ground_truth` (the paper's
and the physical truth; :mod:`~workers.sim.steps`: vertical faces and the cells they block),
:mod:`~workers.sim.simulator` (time-stepped events), :mod:`~workers.sim.record`
(rosbag2 MCAP), :mod:`~workers.sim.bench` (render timings); simulated perception
in :mod:`~workers.sim.frames`, :mod:`~workers.sim.segmenter`, :mod:`~workers.sim.vlm_server`.
Nothing is imported here: importing the package stays cheap.
"""
