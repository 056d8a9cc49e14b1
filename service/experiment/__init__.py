"""The paper's experiments on a virtual clock (``travmap experiment``).

The orchestrator's logic is the same code as in real time; only the clock,
the bus and the perception transports differ:

* **clock** — :class:`clock.VirtualClockLoop` is asyncio's selector loop
  whose ``time()`` is virtual and which jumps to the next timer whenever
  every task is idle. Every ``asyncio.sleep``/``wait_for``/timeout in the
  orchestrator runs on it unchanged, and its ``clock=`` argument (material
  ages, VLM scheduling) is given epoch + loop time.
* **bus** — :class:`membus.MemoryBus` implements the part of
  :class:`service.runtime.bus.Bus` the orchestrator uses (publisher, subscribe,
  queryable, get, stats) with the same buffering and drop semantics, on the
  loop instead of Zenoh's threads (which cannot be virtualised).
* **perception** — :mod:`perception`: the VLM simulator's own answering code
  and the simulated segmenter, called in process; their latency is an
  ``asyncio.sleep`` in virtual time (3-6 s and 0.15 s by default).
* **sensors** — :mod:`runner`: the simulator's events, rendered once per
  group of runs, put on every run's bus at ``t_sim / rate`` of loop time.

Compute takes no virtual time, so a run never loses a frame to a busy CPU;
in real time it may (measured in the tests: within the issue's 10 % RMSE
and 2 coverage points). The real-time ``travmap demo`` stays the
integration check on Zenoh, HTTP and separate processes.

Intervals and deadlines in the pipelines (pose waits, publish-rate caps,
the fusion interval, health's pose timeout) read
:func:`service.pipelines.context.loop_time`, which is ``time.monotonic()`` on
asyncio's own loops and simulated time here. What still reads the wall clock
is only labelling: ``time.time_ns`` stamps of health messages and of the
publish-time attachments (latency measurement), and the rate limit of
repeated log lines.
"""
