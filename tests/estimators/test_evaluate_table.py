"""format_table: the per-part block and the spread over clips, from a hand-made results mapping."""

from __future__ import annotations

from estimators.evaluate import _aggregate, format_table


def _clip(mpjpe: float, occ: float | None, parts: dict[str, float | None]) -> dict:
    return {"mpjpe": mpjpe, "mpjpe_visible": mpjpe - 1.0, "mpjpe_occluded": occ, "pa_mpjpe": mpjpe - 2.0,
            "pck50": 0.5, "pck100": 0.9, "bone_error": 0.0, "parts": parts}


def test_aggregate_and_table_parts_and_clip_spread():
    # 2 seeds x 2 clips; clip 1 has no occluded points in seed 0 and no tail in either seed
    per_seed = [
        [_clip(10.0, 30.0, {"spine": 5.0, "tail": 7.0}), _clip(20.0, None, {"spine": 15.0, "tail": None})],
        [_clip(12.0, 34.0, {"spine": 7.0, "tail": 9.0}), _clip(22.0, 40.0, {"spine": 17.0, "tail": None})],
    ]
    agg = _aggregate(per_seed, [100.0, 120.0])
    assert agg["mpjpe"] == 16.0
    assert agg["spread"]["mpjpe"]["std_clips"] == 5.0  # clip means 11 and 21
    assert agg["spread"]["mpjpe"]["std_seeds"] == 1.0  # seed means 15 and 17
    assert agg["mpjpe_occluded"] == (30.0 + (34.0 + 40.0) / 2) / 2  # NaN-aware means per seed
    assert agg["parts"] == {"spine": 11.0, "tail": 8.0}
    assert agg["spread"]["parts"]["tail"]["std_seeds"] == 1.0
    assert agg["fps"] == 110.0
    raw = _aggregate([[_clip(1.0, None, {"spine": 1.0, "tail": 1.0})]], [float("nan")])
    assert raw["fps"] is None and raw["mpjpe_occluded"] is None
    res = {"methods": {"hgplvm": agg, "raw": raw},
           "protocol": {"frames": 4, "clips": ["a", "b"], "every": 20, "points_per_frame": 27, "seeds": [0, 1],
                        "noise": "default"}}
    table = format_table(res)
    lines = table.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("MPJPE by part"))
    assert "spine" in lines[head] and "tail" in lines[head] and "occluded" in lines[head]
    row = next(line for line in lines[head:] if line.startswith("hgplvm")).split()
    assert row[1:3] == ["11.0", "8.0"] and row[4] == "5.0"  # parts, then | and the clip std of all joints
    assert "std over clips" in table
    assert "MPJPE by part" not in format_table(res, parts=False)
