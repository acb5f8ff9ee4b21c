"""``bench scale`` at a small scale: the recorded fleet reaches the real GCS agent whole, the
recording is cached and reproducible, and the figures the JSON promises are there."""

from __future__ import annotations

import json

from benchmarks import bench_scale, scale_fleet
from protocol import envelope


def test_small_scale_pipeline(tmp_path):
    opts = scale_fleet.FleetOptions(robots=2, minutes=2.0)
    path, rec = scale_fleet.recorded(opts, tmp_path)
    assert not rec["cached"] and rec["submaps"] >= 6
    again, rec2 = scale_fleet.recorded(opts, tmp_path)
    assert again == path and rec2["cached"]  # cached: read back, not recorded again
    stamps, kinds = [], set()
    for stamp, key, data in scale_fleet.read(path):
        env = envelope.decode(data, key)  # every record is a valid envelope for its key
        stamps.append(stamp)
        kinds.add(type(env.body).__name__)
    assert stamps == sorted(stamps) and len(stamps) == rec["records"]
    assert {"SubmapGrid", "SubmapMeta", "Constraint"} <= kinds
    # the same options and seed record the same bytes
    d2 = tmp_path / "again"
    p2, _ = scale_fleet.recorded(opts, d2)
    assert p2.read_bytes() == path.read_bytes()

    r = bench_scale.run(["--robots", "2", "--minutes", "2", "--checkpoint", "4",
                         "--match-every", "3", "--build-every", "2", "--cache", str(tmp_path)])
    assert r["recording"]["cached"]
    assert r["rejects"] == {}  # every recorded item was accepted by the live receive path
    assert r["submaps"] == rec["submaps"]  # every closed submap reached the graph
    assert r["constraints"] >= rec["constraints"]
    assert len(r["rows"]) >= 2 and r["rows"][-1]["store_mb"] > 0
    for k in ("submaps", "constraints", "gcs_rss_mb_max", "optimizer_ms_p95",
              "builder_incremental_ms", "builder_full_ms", "matches_per_cycle",
              "per_1000_submaps"):
        assert k in r
    assert r["builder_full_ms"] > 0 and r["published"] > 0  # lockdowns went out
    assert (tmp_path / "scale.png").read_bytes()[:4] == b"\x89PNG"
    json.dumps(r, default=str)
    assert "| submaps |" in bench_scale.markdown(r)
