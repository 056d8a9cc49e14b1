"""``travmap bench traction``: the slip estimator's cost per odometry message, ours vs scipy.

Three simulated drives (``workers.sim.slip``, 50 Hz odometry and pose, as
``sensors/odom`` arrives) cover the estimator's regimes: OSB (mu 0.5) on a
15 deg climb (partial slip), snow (0.2) on a 12 deg climb (the wheels spin)
and snow on a 15 deg descent (a slide). Every message goes through what
:class:`service.pipelines.slip.SlipPipeline` runs per message, minus the
bus and the map lookup: :meth:`~workers.traction.TractionEstimator.observe`
(a window's quadratic fit every ``window_s``), and for each evidence item
the material's likelihood on the 301-point mu grid and its posterior (the
value the map uses).

Rows, median over ``--repeat`` passes over all the drives, per message:

* ``ours``: that path with :func:`workers.traction.evidence_loglik`;
* ``scipy likelihood``: the same path with the same likelihood written the
  plain way, ``scipy.special.log_ndtr`` and the normal log density on the
  grid (the peer);
* ``decode only``: ``schemas.codec.decode`` of the message, which the service
  pays per message anyway (the scale the estimator is added to).

The per-call rows (us) split ours: ``observe`` on a message that does not
close a window, a window's close (fit and regime), one likelihood (ours and
scipy's) and one posterior. ``agree``: the two likelihoods give the same
posterior on every item (max |p_ours - p_scipy| over the grid < 1e-6).
Target: <= 0.1 ms per message (issue 21).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.codec import decode, encode
from schemas.messages import Twist
from service.cli.bench.common import add_cpu_time, bench_clock, median_ms, table
from workers.sim.slip import ProfileSegment, SlipDrive, SlipDriveParams, simulate_slip_drive
from workers.traction import (
    MU_GRID,
    Evidence,
    MaterialEvidence,
    TractionEstimator,
    TractionParams,
    evidence_loglik,
    posterior,
)

__all__ = ["TARGET_MS", "add_arguments", "drives", "format_table", "run", "scipy_loglik"]

F64 = npt.NDArray[np.float64]
TARGET_MS = 0.1
PRIOR = (0.5, 0.15)  # the VLM's mean and spread: a biased guess for snow, fair for OSB


def drives(seed: int = 0) -> list[SlipDrive]:
    """The three drives: partial slip up OSB, spinning up snow, sliding down snow."""

    def ramp(deg: float, mu: float, length: float) -> list[ProfileSegment]:
        return [ProfileSegment(length_m=length, alpha_rad=math.radians(deg), material=1, mu=mu)]

    return [
        simulate_slip_drive(ramp(15, 0.5, 6.0), drive=SlipDriveParams(v0=0.6), seed=seed),
        simulate_slip_drive(
            ramp(12, 0.2, 10.0), drive=SlipDriveParams(v0=0.6, max_duration_s=20), seed=seed + 1
        ),
        simulate_slip_drive(ramp(-15, 0.2, 6.0), drive=SlipDriveParams(v0=0.3), seed=seed + 2),
    ]


def scipy_loglik(ev: Evidence, params: TractionParams, grid: F64 = MU_GRID) -> F64:
    """:func:`~workers.traction.evidence_loglik`'s model, written the plain way (the peer).

    The same soft bound (mu >= u) with scipy's ``special.log_ndtr`` (Cephes'
    log of the normal CDF), and the normal log densities written out, for the
    point measurement (u = mu) and the slip curve (s = s0 atanh(u / mu)); up
    to a constant per item. (scipy.special, not scipy.stats: the same
    functions underneath, and stats takes seconds to import.)
    """
    from scipy.special import log_ndtr

    sig = params.sigma_u if ev.sigma_u is None else max(ev.sigma_u, params.sigma_u)
    sig_s = params.sigma_slip if ev.sigma_slip is None else max(ev.sigma_slip, params.sigma_slip)

    def log_normal(x: F64 | float, mean: F64 | float, sd: float) -> F64:
        r = (np.asarray(x) - mean) / sd
        out: F64 = -0.5 * r * r - math.log(sd) - 0.5 * math.log(2.0 * math.pi)
        return out

    if ev.kind == "saturated":
        return log_normal(ev.u, grid, sig)
    bound: F64 = log_ndtr((grid - ev.u) / sig)
    if ev.kind == "grip":
        return bound
    s_pred = params.slip_s0 * np.arctanh(np.minimum(ev.u / np.maximum(grid, 1e-9), 0.999))
    return bound + log_normal(ev.slip, s_pred, sig_s)


@dataclass(frozen=True, slots=True)
class _Msg:
    t: float
    pos: F64
    fwd: F64
    v_wheel: float
    alpha: float
    material: int


def _messages(ds: list[SlipDrive]) -> list[list[_Msg]]:
    return [
        [
            _Msg(
                float(d.t_s[k]),
                d.position_w[k],
                d.forward_w[k],
                float(d.v_wheel[k]),
                float(d.alpha[k]),
                int(d.material[k]),
            )
            for k in range(len(d.t_s))
        ]
        for d in ds
    ]


def _add_scipy(acc: MaterialEvidence, ev: Evidence, params: TractionParams) -> None:
    """:meth:`MaterialEvidence.add` with the scipy likelihood."""
    acc.loglik = acc.loglik + scipy_loglik(ev, params)
    if ev.kind == "grip":
        acc.n_grip += 1
    elif ev.kind == "partial":
        acc.n_partial += 1
    else:
        acc.n_saturated += 1
    if ev.slide:
        acc.slide_mu = ev.u if acc.slide_mu is None else min(acc.slide_mu, ev.u)


def _pass(msgs: list[list[_Msg]], params: TractionParams, *, peer: bool) -> list[float]:
    """One pass as the slip pipeline makes it; the used mu after each evidence item.

    peer: the scipy likelihood instead of ours; all else is the same code.
    """
    used: list[float] = []
    for drive in msgs:
        est = TractionEstimator(params)
        acc = MaterialEvidence()
        for m in drive:
            ev = est.observe(m.t, m.pos, m.fwd, m.v_wheel, m.alpha, m.material)
            if ev is None:
                continue
            if peer:
                _add_scipy(acc, ev, params)
            else:
                acc.add(ev, params)
            used.append(posterior(PRIOR[0], PRIOR[1], acc, params).used)
    return used


def _normalised(ll: F64) -> F64:
    p = np.exp(ll - ll.max())
    out: F64 = p / p.sum()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeat", type=int, default=7, help="timed passes (default 7)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed passes first (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated drives (0)")
    add_cpu_time(parser)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ours, the scipy peer and decoding over the drives; the dict is the JSON result."""
    try:
        import scipy
    except ImportError:
        msg = "scipy is not installed (pip install scipy): it is this benchmark's peer"
        raise ValueError(msg) from None
    if args.repeat < 1 or args.warmup < 0:
        msg = "--repeat must be >= 1 and --warmup >= 0"
        raise ValueError(msg)
    clock, clock_name = bench_clock(args)
    params = TractionParams()
    msgs = _messages(drives(args.seed))
    n_msgs = sum(len(d) for d in msgs)

    # The evidence items (and the windows that made them), for the per-call rows.
    items: list[Evidence] = []
    for drive in msgs:
        est = TractionEstimator(params)
        for m in drive:
            ev = est.observe(m.t, m.pos, m.fwd, m.v_wheel, m.alpha, m.material)
            if ev is not None:
                items.append(ev)
    if not items:
        msg = "the drives gave no evidence: the estimator or the simulator changed"
        raise RuntimeError(msg)
    kinds = {k: sum(e.kind == k for e in items) for k in ("grip", "partial", "saturated")}
    agree_err = max(
        float(
            np.abs(
                _normalised(evidence_loglik(e, params)) - _normalised(scipy_loglik(e, params))
            ).max()
        )
        for e in items
    )

    used_ours = _pass(msgs, params, peer=False)
    used_peer = _pass(msgs, params, peer=True)
    used_err = max(abs(a - b) for a, b in zip(used_ours, used_peer, strict=True))

    def ours_once() -> None:
        _pass(msgs, params, peer=False)

    def peer_once() -> None:
        _pass(msgs, params, peer=True)

    wire = [encode(Twist(stamp_ns=int(m.t * 1e9), frame="base_link",
                         linear=np.array([m.v_wheel, 0.0, 0.0]), angular=np.zeros(3)))
            for d in msgs for m in d]  # fmt: skip

    def decode_once() -> None:
        for b in wire:
            decode(b, Twist)

    ours_ms = median_ms(ours_once, repeat=args.repeat, warmup=args.warmup, clock=clock)
    peer_ms = median_ms(peer_once, repeat=args.repeat, warmup=args.warmup, clock=clock)
    decode_ms = median_ms(decode_once, repeat=args.repeat, warmup=args.warmup, clock=clock)

    # Per call, us. observe() on messages that close no window: the first drive's
    # messages fed to a fresh estimator whose window is never allowed to close.
    long_window = TractionParams(window_s=1e9, max_gap_s=1e9)
    first = msgs[0]

    def observe_once() -> None:
        est = TractionEstimator(long_window)
        for m in first:
            est.observe(m.t, m.pos, m.fwd, m.v_wheel, m.alpha, m.material)

    observe_us = 1e3 * median_ms(observe_once, repeat=args.repeat, clock=clock) / len(first)
    windows = [
        [m for m in drive if w0 <= m.t <= w0 + params.window_s]
        for drive in msgs
        for w0 in (drive[0].t + 1.0,)
    ]

    def close_once() -> None:
        for w in windows:
            est = TractionEstimator(params)
            for m in w:
                est.observe(m.t, m.pos, m.fwd, m.v_wheel, m.alpha, m.material)

    close_us = 1e3 * median_ms(close_once, repeat=args.repeat, clock=clock) / len(windows)
    close_us = max(close_us - observe_us * float(np.mean([len(w) for w in windows])), 0.0)

    def per_item(fn: Callable[[Evidence], object]) -> float:
        def once() -> None:
            for e in items:
                fn(e)

        return 1e3 * median_ms(once, repeat=args.repeat, clock=clock) / len(items)

    acc = MaterialEvidence()
    for e in items:
        acc.add(e, params)
    lik_us = per_item(lambda e: evidence_loglik(e, params))
    scipy_us = per_item(lambda e: scipy_loglik(e, params))
    post_us = per_item(lambda _e: posterior(PRIOR[0], PRIOR[1], acc, params))
    per_msg = ours_ms / n_msgs
    return {
        "messages": n_msgs,
        "evidence_items": len(items),
        "kinds": kinds,
        "odom_hz": 50.0,
        "mu_grid": int(MU_GRID.size),
        "scipy": str(getattr(scipy, "__version__", "?")),
        "clock": clock_name,
        "target_ms_per_msg": TARGET_MS,
        "ours_ms_per_msg": round(per_msg, 5),
        "scipy_likelihood_ms_per_msg": round(peer_ms / n_msgs, 5),
        "decode_ms_per_msg": round(decode_ms / n_msgs, 5),
        "speedup_vs_scipy": round(peer_ms / ours_ms, 2),
        "within_target": per_msg <= TARGET_MS,
        "observe_us": round(observe_us, 2),
        "window_close_us": round(close_us, 1),
        "loglik_us": round(lik_us, 2),
        "scipy_loglik_us": round(scipy_us, 2),
        "posterior_us": round(post_us, 2),
        "agree": agree_err < 1e-6 and used_err < 1e-6,
        "agree_max_abs_p": agree_err,
        "agree_max_abs_used_mu": used_err,
    }


def format_table(result: dict[str, Any]) -> str:
    r = result
    head = (
        f"{r['messages']} odometry messages at {r['odom_hz']:.0f} Hz (3 drives), "
        f"{r['evidence_items']} evidence items {r['kinds']}, mu grid {r['mu_grid']}, "
        f"scipy {r['scipy']}; {r['clock']} clock; target {r['target_ms_per_msg']} ms/msg\n"
    )
    per_msg = table(
        [
            ("ours", f"{r['ours_ms_per_msg'] * 1e3:.1f}", "1.00"),
            (
                "scipy likelihood",
                f"{r['scipy_likelihood_ms_per_msg'] * 1e3:.1f}",
                f"{r['scipy_likelihood_ms_per_msg'] / r['ours_ms_per_msg']:.2f}",
            ),
            (
                "decode only",
                f"{r['decode_ms_per_msg'] * 1e3:.1f}",
                f"{r['decode_ms_per_msg'] / r['ours_ms_per_msg']:.2f}",
            ),
        ],
        header=("per message", "us", "x ours"),
    )
    per_call = table(
        [
            ("observe (no window closes)", f"{r['observe_us']:.1f}"),
            ("window close (fit, regime)", f"{r['window_close_us']:.1f}"),
            ("likelihood, ours", f"{r['loglik_us']:.1f}"),
            ("likelihood, scipy", f"{r['scipy_loglik_us']:.1f}"),
            ("posterior", f"{r['posterior_us']:.1f}"),
        ],
        header=("per call", "us"),
    )
    verdict = (
        f"within target: {'yes' if r['within_target'] else 'NO'}; likelihoods agree: "
        f"{'yes' if r['agree'] else 'NO'} (max |dp| {r['agree_max_abs_p']:.1e})"
    )
    return f"{head}{per_msg}\n\n{per_call}\n{verdict}"
