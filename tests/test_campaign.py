"""eval.campaign: the held-out CR-vs-env-steps table and plot of the training campaign."""

import json

import pytest

from eval import campaign


def _results(cr_full, cr_fall):
    aggs = [{"set": "full", "push": 0.0, "method": "iFSQ", "cr": cr_full, "joint_err": 1.5},
            {"set": "fall_recovery", "push": 0.0, "method": "iFSQ", "cr": cr_fall, "joint_err": 2.0},
            {"set": "full", "push": 1.0, "method": "iFSQ", "cr": 0.3, "joint_err": 2.0},
            {"set": "full", "push": 0.0, "method": "Other", "cr": 0.99, "joint_err": 0.1}]
    return {"meta": {"corpus": "c.npz"}, "methods": ["iFSQ", "Other"], "aggregates": aggs}


def test_rows_append_replace_sort_and_plot(tmp_path):
    res = tmp_path / "results.json"
    out = tmp_path / "campaign.csv"
    res.write_text(json.dumps(_results(0.5, 0.4)))
    campaign.main(["--results", str(res), "--method", "iFSQ", "--env-steps", "500", "--csv", str(out)])
    res.write_text(json.dumps(_results(0.6, 0.45)))
    campaign.main(["--results", str(res), "--method", "iFSQ", "--env-steps", "200", "--csv", str(out)])
    res.write_text(json.dumps(_results(0.7, 0.5)))
    campaign.main(["--results", str(res), "--method", "iFSQ", "--env-steps", "500", "--csv", str(out)])
    rows = campaign.csv.DictReader(out.open())
    got = [(int(r["env_steps"]), float(r["full_cr"]), float(r["fall_recovery_cr"]), r["push_1_cr"]) for r in rows]
    assert got == [(200, 60.0, 45.0, "30.0"), (500, 70.0, 50.0, "30.0")]  # the 500 row was replaced
    assert out.with_suffix(".png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="method 'MLP' not in the results"):
        campaign.main(["--results", str(res), "--method", "MLP", "--env-steps", "1", "--csv", str(out)])
