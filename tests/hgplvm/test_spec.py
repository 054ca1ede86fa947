from __future__ import annotations

import json

import pytest

from hgplvm import TreeSpec


def tree_dict():
    return {
        "nodes": [
            {"name": "a", "columns": [[0, 3]], "latent_dim": 2},
            {"name": "b", "columns": [3, [4, 6]], "latent_dim": 1},
            {"name": "root", "children": ["a", "b"], "latent_dim": 2},
        ]
    }


def test_round_trip_and_queries():
    spec = TreeSpec.from_dict(tree_dict())
    assert spec.roots == ("root",)
    assert spec.leaves == ("a", "b")
    assert spec["b"].columns == (3, 4, 5)
    assert spec.bottom_up().index("root") == 2
    assert TreeSpec.from_json(json.dumps(spec.to_dict())) == spec
    assert TreeSpec.from_dict(spec.to_dict()).to_dict() == spec.to_dict()


def test_mapping_form_of_nodes():
    d = {"nodes": {"x": {"columns": [[0, 2]], "latent_dim": 1}}}
    assert TreeSpec.from_dict(d).roots == ("x",)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["nodes"][2]["children"].append("zz"), "unknown child 'zz'"),
        (lambda d: d["nodes"][1].update(columns=[[2, 6]]), "column 2 is owned by both"),
        (lambda d: d["nodes"][1].update(columns=[[4, 6]]), r"columns \[3\] are owned by no leaf"),
        (lambda d: d["nodes"][0].update(latent_dim=0), "latent_dim"),
        (lambda d: d["nodes"][0].pop("columns"), "must own at least one column"),
        (lambda d: d["nodes"][0].update(children=["root"], columns=None), "cycle"),
        (lambda d: d["nodes"][0].update(kernel="cubic"), "unknown kernel"),
        (lambda d: d["nodes"].append({"name": "a", "columns": [9], "latent_dim": 1}), "defined twice"),
        (lambda d: d["nodes"].append({"name": "r2", "children": ["a"], "latent_dim": 1}), "several parents"),
        (lambda d: d["nodes"][0].update(bogus=1), "unknown keys"),
        (lambda d: d["nodes"][1].update(columns=[[5, 3]]), "reversed"),
    ],
)
def test_invalid_specs_name_the_problem(mutate, message):
    d = tree_dict()
    mutate(d)
    with pytest.raises(ValueError, match=message):
        TreeSpec.from_dict(d)


def test_multiple_roots_must_partition_rows():
    d = tree_dict()
    d["nodes"][2]["rows"] = [[0, 5]]
    d["nodes"].append({"name": "root2", "children": ["a", "b"], "latent_dim": 2, "rows": [[5, 10]]})
    spec = TreeSpec.from_dict(d)
    assert set(spec.roots) == {"root", "root2"}
    spec.validate_rows(10)
    with pytest.raises(ValueError, match="covered by no root"):
        spec.validate_rows(12)
    d["nodes"][3]["rows"] = [[4, 10]]
    with pytest.raises(ValueError, match="covered by roots"):
        TreeSpec.from_dict(d)


def test_columns_must_match_data():
    spec = TreeSpec.from_dict(tree_dict())
    with pytest.raises(ValueError, match="Y has 7 columns"):
        spec.validate_columns(7)
