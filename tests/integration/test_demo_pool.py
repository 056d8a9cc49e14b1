"""``travmap demo --workers N`` and ``--vlm-url``: the demo through the perception pool."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.integration.test_service import SHORT_SCENE
from workers.sim.frames import FrameRegistry, MaterialTable
from workers.sim.vlm_server import VLMSimServer


def _demo(tmp_path: Path, *extra: str, env: dict[str, str] | None = None) -> dict[str, object]:
    scene_file = tmp_path / "short.json"
    scene_file.write_text(json.dumps(SHORT_SCENE))
    proc = subprocess.run(
        [sys.executable, "-m", "service", "demo", "--scene", str(scene_file), "--rate", "2.0",
         "--vlm-latency", "0.5,1.0", "--out", str(tmp_path / "out"), "--json", *extra],
        capture_output=True, text=True, timeout=150, check=False, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return metrics


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_demo_with_three_worker_processes_shares_the_frames(tmp_path: Path) -> None:
    m = _demo(tmp_path, "--workers", "3")
    per = m["requests_per_worker"]
    assert isinstance(per, dict)
    assert set(per) == {"sim-w0", "sim-w1", "sim-w2"}
    total = sum(per.values())
    assert total >= 30
    # Every worker takes a real share; the >= 20 % rule on a fixed request load is
    # test_pool.py's. Here the workers start at different moments of a loaded run.
    assert min(per.values()) >= 0.1 * total, per
    assert m["seg_retries"] == 0
    assert isinstance(m["rmse"], float)
    assert m["rmse"] < 25
    assert isinstance(m["coverage_pct"], float)
    assert m["coverage_pct"] > 50
    for i in range(3):  # each worker process logged that it was ready
        assert "ready on" in (tmp_path / "out" / f"worker-{i}.log").read_text()


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_demo_asks_the_vlm_at_the_given_url_with_the_key_from_the_environment(
    tmp_path: Path,
) -> None:
    # An OpenAI-compatible server of our own (not the demo's simulator): it knows one frame
    # of concrete and answers every image from it, and it insists on a key.
    labels = np.zeros((120, 212), np.int16)
    registry = FrameRegistry()
    registry.register(1, np.full((120, 212, 3), 128, np.uint8), labels)
    table = MaterialTable(
        names=("concrete", "snow", "rubber"), friction=(0.75, 0.2, 0.8),
        aliases=(("grey concrete",), ("white snow",), ("black rubber",)),
    )  # fmt: skip
    with VLMSimServer(
        registry, table, latency_s=0.1, api_key="sk-from-env", model="served-model", seed=0
    ) as srv:
        env = dict(os.environ, OPENAI_API_KEY="sk-from-env")
        url = srv.url
        m = _demo(tmp_path, "--vlm-url", url, "--vlm-model", "served-model", env=env)
        stats = srv.stats()
    assert m["vlm"] == url
    assert isinstance(m["vlm_requests"], int)
    assert m["vlm_requests"] >= 1
    assert stats.requests >= 1  # the demo's service asked this server ...
    assert stats.bad_requests == 0  # ... with the key (a wrong or missing one is a 401)
    assert stats.answered >= 1
