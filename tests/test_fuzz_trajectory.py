"""Property-based bad input for the Trajnet++ and ETH/UCY readers: only the project's error type may escape."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unihumotion.converters.registry import get_converter
from unihumotion.errors import UnihumotionError

VALUE = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                  st.none(), st.booleans(), st.lists(st.integers(), max_size=2), st.just({}))
GOOD_TRACK = {"f": 10, "p": 1, "x": 1.0, "y": 2.0}
GOOD_SCENE = {"id": 0, "p": 1, "s": 0, "e": 200, "fps": 2.5, "tag": [1, []]}


def _read_all(name: str, root: Path) -> None:
    conv = get_converter(name)(root)
    for ref in conv.sequences():
        conv.read(ref)


def _check(name: str, filename: str, text: str | bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        path = root / filename
        path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
        try:
            _read_all(name, root)
        except UnihumotionError as err:
            assert filename in str(err)


@st.composite
def mutated_ndjson(draw):
    lines = []
    for i in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["track", "scene"]))
        rec = dict(GOOD_TRACK if kind == "track" else GOOD_SCENE)
        rec["f" if kind == "track" else "s"] = 10 * i
        if draw(st.booleans()):
            key = draw(st.sampled_from(sorted(rec)))
            if draw(st.booleans()):
                rec.pop(key)
            else:
                rec[key] = draw(VALUE)
        lines.append(json.dumps({kind: rec}, allow_nan=True))
    text = "\n".join(lines) + "\n"
    cut = draw(st.integers(0, len(text)))
    return text[:cut] if draw(st.booleans()) else text


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_ndjson())
def test_trajnetpp_reader_only_raises_our_error(text):
    _check("trajnetpp", "scene.ndjson", text)


@settings(max_examples=50, deadline=None)
@given(st.binary(max_size=200))
def test_trajnetpp_random_bytes(data):
    _check("trajnetpp", "scene.ndjson", data)


@st.composite
def mutated_txt(draw):
    rows = []
    for i in range(draw(st.integers(1, 8))):
        cells = [str(10 * i), "1.0", "0.5", "1.5"]
        if draw(st.booleans()):
            k = draw(st.integers(0, 3))
            cells[k] = draw(st.sampled_from(["nan", "inf", "-", "1e999", "x", "", "3.5", "1e18", "-7"]))
        if draw(st.integers(0, 5)) == 0:
            cells = cells[: draw(st.integers(0, 5))]
        rows.append("\t".join(cells))
    return "\n".join(rows) + "\n"


@settings(max_examples=150, deadline=None)
@given(mutated_txt())
def test_eth_ucy_txt_reader_only_raises_our_error(text):
    _check("eth_ucy", "scene.txt", text)


@settings(max_examples=50, deadline=None)
@given(st.binary(max_size=200))
def test_eth_ucy_random_bytes(data):
    _check("eth_ucy", "scene.txt", data)
