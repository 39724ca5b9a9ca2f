"""bench/dds_restart.py: a restarted relay's first message reaches the sink, on the shipped profile
and on the same profile with Fast DDS's default announcement period."""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import dds_restart  # noqa: E402

pytestmark = [pytest.mark.ros]


def test_every_restarted_relay_is_heard_on_both_profiles(tmp_path: Path) -> None:
    out = tmp_path / "restart.json"
    assert dds_restart.main(["--trials", "2", "--gap", "0.1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["ready_to_first"]
    assert set(res) == {"avo_profile", "fast_dds_default_period"}
    for r in res.values():
        assert r["n"] == 2 and r["later_than_10s"] == 0 and len(r["ready_to_first_s"]) == 2, res
        assert 0 <= r["ready_to_first_median_s"] <= r["ready_to_first_max_s"] < 10, res


def test_the_default_period_variant_differs_from_the_shipped_profile_only_in_its_period(
    tmp_path: Path,
) -> None:
    ns = {"f": dds_restart.NS}
    variant = ET.parse(dds_restart.default_period_profile(tmp_path / "p.xml")).getroot()
    shipped = ET.parse(dds_restart.LOCALHOST_UDP_PROFILE).getroot()
    assert shipped.find(".//f:builtin/f:discovery_config/f:leaseAnnouncement", ns) is not None
    assert variant.find(".//f:builtin/f:discovery_config", ns) is None
    for d in shipped.iter(f"{{{dds_restart.NS}}}builtin"):
        for c in d.findall("f:discovery_config", ns):
            d.remove(c)
    assert ET.tostring(variant) == ET.tostring(shipped)
