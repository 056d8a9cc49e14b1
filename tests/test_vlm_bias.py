"""A biased simulated VLM (--vlm-bias): the real HTTP server, the real OpenAIVLM client.

A real model is biased as well as noisy (issue 21): snow called 0.5 where
the truth is 0.2. The bias must reach the answers exactly, per material and
per wording, and the preset must hold the errors it claims.
"""

from __future__ import annotations

import pytest

from tests.test_vlm_server import KEY, MAIN, TABLE, render
from workers.perception import OpenAIVLM
from workers.sim.frames import FrameRegistry
from workers.sim.vlm_server import VLM_BIAS_PRESET, VLMBias, VLMSimServer, parse_vlm_bias


def test_parse_the_spec_and_the_preset() -> None:
    b = parse_vlm_bias("snow=0.3, rubber=-0.2")
    assert dict(b.per_material) == {"snow": 0.3, "rubber": -0.2}
    assert b.name_spread == 0.0
    p = parse_vlm_bias("preset", seed=3)
    assert p.per_material["snow"] == 0.3
    assert p.name_spread == 0.1
    assert max(abs(d) for d in VLM_BIAS_PRESET.per_material.values()) <= 0.3
    for bad in ("snow", "snow=much", "=0.2", ""):
        with pytest.raises(ValueError, match="--vlm-bias"):
            parse_vlm_bias(bad)
    with pytest.raises(ValueError, match="within"):
        VLMBias(per_material={"snow": 2.0})


def test_the_words_spread_is_fixed_per_name_and_bounded() -> None:
    b = VLMBias(per_material={}, name_spread=0.1, seed=7)
    names = [f"wood {k}" for k in range(200)]
    offs = [b.offset("osb", n) for n in names]
    assert all(abs(o) <= 0.1 for o in offs)
    assert max(offs) - min(offs) > 0.15  # spread over the range, not one value
    assert [b.offset("osb", n) for n in names] == offs  # the same words, the same error


async def test_the_server_answers_with_the_bias() -> None:
    reg = FrameRegistry()
    reg.register(1_000, render(MAIN, 0), MAIN)
    bias = VLMBias(per_material={"snow": 0.3, "rubber": -0.25})
    with VLMSimServer(reg, TABLE, latency_s=0.0, mu_noise=0.0, seed=1, api_key=KEY,
                      bias=bias) as srv:  # fmt: skip
        async with OpenAIVLM(base_url=srv.url, api_key=KEY, trust_env=False, seed=0) as vlm:
            answer = await vlm.recognize(render(MAIN, 0))
    mu = {TABLE.lookup(m.name): m.mu for m in answer.materials}
    assert mu[0] == pytest.approx(0.5)  # snow: 0.2 + 0.3
    assert mu[2] == pytest.approx(0.55)  # rubber: 0.8 - 0.25
    assert mu[1] == pytest.approx(0.5)  # osb: unbiased
