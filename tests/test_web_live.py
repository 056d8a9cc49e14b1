"""The live view's pure parts and its servers on loopback, fed by hand-made messages.

* one colour table per layer (service.render), the same in every picture;
* the map reconstruction and what a reader must redraw (service.web.live);
* the page's binary frame decoded as the page decodes it;
* the HTTP side of the web server and its WebSocket, with a real client;
* the Foxglove layout in deploy/ is the one the code makes, on the bridge's topics.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
from pathlib import Path

import httpx
import numpy as np
import pytest

from schemas.grid import GridSpec
from schemas.messages import GridMap, GridWindow, Health, Transform
from schemas.windows import crop_window
from service import render
from service.runtime.keys import Keys
from service.web.live import LiveMap, layer_frame

REPO = Path(__file__).resolve().parents[1]
SPEC = GridSpec(origin_x=-1.0, origin_y=2.0, resolution=0.5, width=5, height=4)


def trav(seq: int, occ: np.ndarray | None = None, *, stamp_ns: int | None = None) -> GridMap:
    if occ is None:
        occ = np.full((4, 5), -1, np.int8)
        occ[1, 2] = 40
    interp = np.zeros((4, 5), bool)
    interp[1, 2] = True
    return GridMap(
        stamp_ns=10 + seq if stamp_ns is None else stamp_ns, spec=SPEC,
        layers={"occupancy": occ, "interpolated": interp},
        kinds={"occupancy": "occupancy", "interpolated": "mask"}, seq=seq,
    )  # fmt: skip


def health(n: int, stamp_s: float, node: str = "travmap") -> Health:
    return Health(node=node, stamp_ns=int(stamp_s * 1e9), status="ok",
                  counters={"scans": n, "vlm_requests": n // 2}, gauges={"load": 0.5})  # fmt: skip


# --- colours ------------------------------------------------------------------------


def test_codes_follow_the_documented_quantisation() -> None:
    v = np.array([np.nan, 0.0, 50.0, 100.0, 150.0, -3.0, 0.2])
    c = render.codes("traversability", v)
    expect = [0] + [1 + round(min(max(x / 100, 0), 1) * 254) for x in v[1:]]
    assert c.tolist() == expect
    assert render.codes("slope", np.array([15.0])).tolist() == [1 + round(0.5 * 254)]


def test_every_layer_has_a_table_with_unknown_grey_first() -> None:
    for name, style in render.LAYERS.items():
        colors = style.colors()
        assert tuple(colors[0]) == render.UNKNOWN_RGB, name
        if not style.categorical:
            assert colors.shape == (256, 3)
            assert len({tuple(c) for c in colors[1:]}) > 100, name  # a ramp, not a flat colour


def test_colorize_layer_is_the_table_north_up() -> None:
    values = np.array([[0.0, np.nan], [100.0, 50.0]])  # row 0 is the south
    rgb = render.colorize_layer("traversability", values)
    lut = render.lut("trav")
    assert tuple(rgb[1, 0]) == tuple(lut[1])  # south-west, 0: green, drawn at the bottom
    assert tuple(rgb[1, 1]) == render.UNKNOWN_RGB
    assert tuple(rgb[0, 0]) == tuple(lut[255])  # north-west, 100: red
    assert tuple(lut[1]) == (40, 170, 60)
    assert tuple(lut[255]) == (220, 40, 30)


def test_the_page_gets_the_very_tables_the_pngs_use() -> None:
    cm = render.colormaps_json({3: "white snow"})
    for name, style in render.LAYERS.items():
        assert cm["layers"][name]["colors"] == style.colors().tolist()
        assert (cm["layers"][name]["vmin"], cm["layers"][name]["vmax"]) == (style.vmin, style.vmax)
    assert cm["materials"] == {"3": "white snow"}
    json.dumps(cm, allow_nan=False)


def test_material_ids_get_palette_colours_and_none_is_grey() -> None:
    ids = np.array([[-1, 0, 1, 12]])
    style = render.LAYERS["material"]
    c = render.codes(style, style.values(ids))
    n = len(style.colors()) - 1
    assert c.tolist() == [[0, 1, 2, 1 + 12 % n]]


def test_an_unknown_layer_or_colour_map_is_named() -> None:
    with pytest.raises(ValueError, match="unknown layer 'nope'"):
        render.codes("nope", np.zeros(2))
    with pytest.raises(ValueError, match="unknown colour map 'jet'"):
        render.colorize(np.zeros((2, 2)), 0, 1, cmap="jet")


def test_layer_picture_has_title_map_and_legend() -> None:
    values = np.full((10, 20), np.nan)
    values[6:9, 12:18] = 30.0  # away from the scale bar (bottom left)
    img = render.layer_picture("traversability", values, resolution=0.25, max_scale=4)
    assert img.shape[1] >= 80  # 20 columns at 4 px
    lut = render.lut("trav")
    code = render.codes("traversability", np.array([30.0]))[0]
    map_part = img[28 : 28 + 40, :80]  # below the 28-px title bar
    assert (map_part == lut[code]).all(axis=2).sum() == 3 * 6 * 16  # 18 cells of 4 x 4 px
    assert (map_part[:4, :4] == render.UNKNOWN_RGB).all()
    assert img.shape[0] > 28 + 40 + 30  # and a legend below


# --- reconstruction ---------------------------------------------------------------


def _window(seq: int, win: tuple[int, int, int, int], value: int) -> tuple[GridWindow, np.ndarray]:
    """A window of ``trav(seq)`` with its cells set to ``value``; and the whole grid after."""
    occ = trav(seq).layers["occupancy"].copy()
    i0, i1, j0, j1 = win
    occ[i0:i1, j0:j1] = value
    return crop_window(trav(seq, occ), win), occ


def test_windows_rebuild_the_full_grid() -> None:
    live = LiveMap()
    first = live.on_grid("map/traversability", trav(1))
    assert first is not None
    assert first.changed_since(0) == ((0, 4, 0, 5), True)
    w2, _ = _window(2, (0, 1, 0, 2), 7)
    w3, _ = _window(3, (2, 4, 3, 5), 9)
    live.on_grid("map/traversability", w2)
    s3 = live.on_grid("map/traversability", w3)
    assert s3 is not None
    occ = s3.grid.layers["occupancy"]
    assert (occ[0, :2] == 7).all()
    assert (occ[2:4, 3:5] == 9).all()
    assert occ[1, 2] == 40  # untouched cells keep the full grid's value
    assert s3.grid.seq == 3
    assert live.on_grid("map/traversability", _window(2, (0, 1, 0, 1), 1)[0]) is None  # stale
    assert live.layers["map/traversability"].grid.layers["occupancy"][0, 0] == 7


def test_a_reader_redraws_the_union_of_what_it_missed() -> None:
    live = LiveMap()
    live.on_grid("map/traversability", trav(1))
    live.on_grid("map/traversability", _window(2, (0, 1, 0, 1), 5)[0])
    s3 = live.on_grid("map/traversability", _window(3, (2, 4, 3, 5), 6)[0])
    assert s3 is not None
    assert s3.changed_since(1) == ((0, 4, 0, 5), False)  # union of (0,1,0,1) and (2,4,3,5)
    assert s3.changed_since(2) == ((2, 4, 3, 5), False)
    assert s3.changed_since(3) is None
    s4 = live.on_grid("map/traversability", trav(4))  # a full grid: all of it
    assert s4 is not None
    assert s4.changed_since(3) == ((0, 4, 0, 5), False)
    # A restarted service counts from 1 again, with newer stamps: readers start over.
    s5 = live.on_grid("map/traversability", trav(1, stamp_ns=10**12))
    assert s5 is not None
    assert s5.changed_since(4) == ((0, 4, 0, 5), True)
    assert live.restarts == 1


def test_health_counters_going_down_are_one_restart() -> None:
    now = [0.0]
    live = LiveMap(clock=lambda: now[0])
    live.on_health(health(10, 1.0))
    live.on_health(health(20, 2.0))
    assert live.health_json()["nodes"]["travmap"]["rates"]["scans"] == pytest.approx(10.0)
    now[0] = 5.0
    assert live.service_state() == "silent"
    live.on_health(health(1, 6.0))  # counters from zero: a new service
    live.on_grid("map/traversability", trav(3))
    live.on_grid("map/traversability", trav(1, stamp_ns=10**12))  # its seq: the same restart
    h = live.health_json()
    assert h["restarts"] == 1
    assert h["service"] == "up"
    assert h["nodes"]["travmap"]["rates"] == {}  # no rate across a restart


def test_pose_path_and_workers() -> None:
    live = LiveMap()
    for k in range(30):
        yaw = math.pi / 2
        m = np.eye(4)
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:3, 3] = (0.01 * k, 0.0, 0.5)
        live.on_tf(Transform(stamp_ns=k + 1, parent="map", child="base_link", matrix=m))
    assert len(live.path) == 6  # 0.29 m in 5 cm steps
    # Token keys as service.runtime.keys.Keys.worker_token makes them: name/role/backend/capacity.
    live.on_worker(Keys().worker_token("sam3-a", "segment", "sam3", 2), True)
    live.on_worker(Keys().worker_token("sam3-b", "segment", "sam3", 1), True)
    live.on_worker(Keys().worker_token("sam3-b", "segment", "sam3", 1), False)
    load = Health(node="sam3-a", stamp_ns=1, status="ok", counters={"served": 3},
                  gauges={"in_flight": 1.0, "capacity": 2.0, "latency_ms": 40.0})  # fmt: skip
    live.on_health(load)
    w = live.health_json()["workers"]
    assert w["alive"] == 1
    a = w["items"]["sam3-a"]
    assert (a["alive"], a["load"], a["role"], a["backend"], a["capacity"]) == (
        True, 0.5, "segment", "sam3", "2",
    )  # fmt: skip
    assert w["items"]["sam3-b"]["alive"] is False
    assert w["items"]["sam3-b"]["load"] is None


def _decode_frame(frame: bytes) -> tuple[dict, np.ndarray, np.ndarray | None]:
    """As app.js's onLayer does."""
    (hl,) = struct.unpack_from("<I", frame)
    head = json.loads(frame[4 : 4 + hl])
    i0, i1, j0, j1 = head["window"]
    n = (i1 - i0) * (j1 - j0)
    codes = np.frombuffer(frame, np.uint8, n, 4 + hl).reshape(i1 - i0, j1 - j0)
    interp = None
    if len(head["planes"]) > 1:
        interp = np.frombuffer(frame, np.uint8, n, 4 + hl + n).reshape(i1 - i0, j1 - j0)
    return head, codes, interp


def test_layer_frame_carries_the_window_codes_and_interpolation() -> None:
    live = LiveMap()
    st = live.on_grid("map/traversability", trav(7), pub_ns=123)
    style = render.LAYERS["traversability"]
    frame = layer_frame(style, st, (1, 3, 1, 4), full=False)
    assert frame is not None
    head, codes, interp = _decode_frame(frame)
    assert (head["seq"], head["pub_ns"], head["window"]) == (7, 123, [1, 3, 1, 4])
    assert head["spec"] == SPEC.to_dict()
    want = render.codes(style, style.values(trav(7).layers["occupancy"][1:3, 1:4]))
    np.testing.assert_array_equal(codes, want)
    assert interp is not None
    assert interp[0, 1] == 1
    assert interp.sum() == 1
    assert layer_frame(render.LAYERS["slope"], st, (0, 1, 0, 1), full=True) is None
    # An assumed-friction mask travels as a third plane, named.
    g = trav(8)
    assumed = np.zeros((4, 5), bool)
    assumed[3, 4] = True
    g2 = GridMap(stamp_ns=1, spec=SPEC, layers={**g.layers, "assumed": assumed},
                 kinds={**g.kinds, "assumed": "mask"}, seq=8)  # fmt: skip
    frame = layer_frame(style, live.on_grid("map/traversability", g2), (0, 4, 0, 5), full=True)
    assert frame is not None
    (hl,) = struct.unpack_from("<I", frame)
    head = json.loads(frame[4 : 4 + hl])
    assert head["planes"] == ["codes", "interpolated", "assumed"]
    third = np.frombuffer(frame, np.uint8, 20, 4 + hl + 40).reshape(4, 5)
    np.testing.assert_array_equal(third, assumed)


# --- the servers ------------------------------------------------------------------


async def test_web_server_serves_page_tables_state_and_explain() -> None:
    from websockets.asyncio.client import connect

    from service.web.server import ExplainLookupError, WebServer

    asked: list[tuple[float, float]] = []

    async def explain(x: float, y: float) -> dict:
        asked.append((x, y))
        if x > 100:
            msg = "the service could not explain (150, 0): outside the map"
            raise ExplainLookupError(msg, 404)
        return {"alpha_deg": 12.5, "mu": 0.6, "material": "grass"}

    live = LiveMap()
    live.on_grid("map/traversability", trav(4))
    async with WebServer(live, port=0, explain=explain) as web, httpx.AsyncClient() as http:
        page = await http.get(web.url)
        assert page.status_code == 200
        assert '<canvas id="map"' in page.text
        js = await http.get(web.url + "app.js")
        assert "text/javascript" in js.headers["content-type"]
        cm = (await http.get(web.url + "colormaps.json")).json()
        assert cm["layers"]["traversability"]["colors"][255] == [220, 40, 30]
        state = (await http.get(web.url + "api/state")).json()
        assert state["layers"]["traversability"]["seq"] == 4
        ok = await http.get(web.url + "api/explain", params={"x": "1.5", "y": "-2"})
        assert ok.json()["fields"]["mu"] == 0.6
        bad = await http.get(web.url + "api/explain", params={"x": "150", "y": "0"})
        assert bad.status_code == 404
        assert "outside the map" in bad.json()["error"]
        assert (await http.get(web.url + "api/explain", params={"x": "nan"})).status_code == 400
        assert (await http.get(web.url + "nothing")).status_code == 404
        assert asked == [(1.5, -2.0), (150.0, 0.0)]

        async with connect(f"ws://127.0.0.1:{web.port}/ws") as ws:
            hello = json.loads(await ws.recv())
            assert hello["type"] == "hello"
            assert hello["explain"] is True
            assert json.loads(await ws.recv())["type"] == "path"
            assert json.loads(await ws.recv()) == {"type": "plan", "plan": None}
            head, codes, _ = _decode_frame(await ws.recv())
            assert head["full"]
            assert head["seq"] == 4
            live.on_grid("map/traversability", _window(5, (1, 2, 2, 3), 3)[0])
            while True:  # health frames may come between
                msg = await asyncio.wait_for(ws.recv(), 3.0)
                if isinstance(msg, bytes):
                    break
            head, codes, _ = _decode_frame(msg)
            assert (head["seq"], head["window"], head["full"]) == (5, [1, 2, 2, 3], False)
            assert codes.shape == (1, 1)


def test_parse_host_port_names_what_is_wrong() -> None:
    from service.web.server import parse_host_port

    assert parse_host_port("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_host_port("[::1]:0") == ("::1", 0)
    for bad, why in (("8080", "HOST:PORT"), ("h:x", "not a number"), ("h:70000", "0..65535")):
        with pytest.raises(ValueError, match=why):
            parse_host_port(bad)


def test_the_shipped_foxglove_layout_is_the_one_the_code_makes() -> None:
    from service.web.foxglove_bridge import GRID_LAYERS, TOPICS, layout

    shipped = json.loads((REPO / "deploy" / "foxglove" / "travmap.json").read_text())
    assert shipped == layout(), "regenerate: python -c 'from service.web.foxglove_bridge ...'"
    text = json.dumps(shipped)
    for topic in TOPICS.values():
        if topic != "/tf":  # transforms need no panel setting
            assert f'"{topic}"' in text, topic
    three = shipped["content"]["items"][0]["content"]
    assert three["panelType"] == "ThreeDee"
    for name in GRID_LAYERS:
        assert three["config"]["topics"][TOPICS[name]]["colorMode"] == "rgba-fields"
