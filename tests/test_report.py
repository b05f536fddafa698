"""report.html shows every stage of a run: held-out frames, co-design curves, the baked texture and the
Mitsuba cross-check's renders per light; every <img> is a PNG that decodes."""

from __future__ import annotations

import base64
import json
from html.parser import HTMLParser
from pathlib import Path

import pytest

from codesign import cli
from tests import data_factories as F


class _Sections(HTMLParser):
    """Collects, per <h2> heading, the images that follow it."""

    def __init__(self):
        super().__init__()
        self.sections: dict[str, list[str]] = {"": []}
        self.current, self._in_h2 = "", False

    def handle_starttag(self, tag, attrs):
        if tag == "h2":
            self._in_h2 = True
            self.current = ""
        elif tag == "img":
            self.sections.setdefault(self.current, []).append(dict(attrs).get("src", ""))

    def handle_endtag(self, tag):
        if tag == "h2":
            self._in_h2 = False
            self.sections.setdefault(self.current, [])

    def handle_data(self, data):
        if self._in_h2:
            self.current += data


@pytest.mark.slow
def test_report_shows_every_stage_with_the_mitsuba_renders(tmp_path: Path):
    try:
        from codesign.crosscheck.mitsuba import available_variant

        available_variant()
    except ImportError as e:
        pytest.skip(f"Mitsuba is not usable here: {e}")
    # A 20-step base field (not tiny_tables' 5 s one): the report's sections and images are checked, not the fit.
    scene = F.write_scene(tmp_path / "scene", train={"max_seconds": 0.0, "steps": 20},
                          crosscheck={"enabled": True, "spp": 1, "max_frames": 1})
    out = tmp_path / "run"
    assert cli.main(["optimize", str(scene), "--out", str(out), "-q"]) == 0
    parser = _Sections()
    parser.feed((out / "report.html").read_text())
    sections = parser.sections
    for heading in ("Held-out frames", "Co-design curves", "The change on the texture", "Mitsuba 3 cross-check"):
        match = [k for k in sections if k.startswith(heading)]
        assert match, f"no section {heading!r} in {list(sections)}"
        assert sections[match[0]], f"section {heading!r} has no images"
    mitsuba = sections[[k for k in sections if k.startswith("Mitsuba")][0]]
    lights = json.loads((out / "metrics.json").read_text())["crosscheck"]
    n_lights = sum(1 for k, v in lights.items() if k != "mean" and isinstance(v, dict) and "before" in v)
    assert len(mitsuba) == 4 * n_lights  # before, its estimator output, after, its estimator output per light
    for src in (s for imgs in sections.values() for s in imgs):
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
