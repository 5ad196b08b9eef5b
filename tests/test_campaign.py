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


def test_rows_carry_window_bootstrap_intervals(tmp_path):
    """With clips in the results, the unpushed full-set CR gets its 95 % window-resampling interval: window x
    completed (100 frames), window y failed in both its draws (2 × 100 frames, kept together), so a resample
    is {x, x}, {x, y} or {y, y}: CR 100, 33 or 0 % (p = 1/4, 1/2, 1/4) and the bounds are exactly 0 and 100;
    pushed rollouts and other methods are left out; a set without clips leaves its bounds blank; the plot
    draws the bars."""
    res = _results(0.5, 0.4)
    clip = {"method": "iFSQ", "set": "full", "push": 0.0, "frames": 100}
    res["clips"] = [dict(clip, clip="x", cr=1.0), dict(clip, clip="y", cr=0.0), dict(clip, clip="y", cr=0.0),
                    dict(clip, clip="x", cr=0.0, push=1.0), dict(clip, clip="z", cr=1.0, method="Other")]
    row = campaign.row_of(res, "iFSQ")
    assert (row["full_cr_lo"], row["full_cr_hi"]) == (0.0, 100.0)
    assert "fall_recovery_cr_lo" not in row
    path, out = tmp_path / "results.json", tmp_path / "campaign.csv"
    path.write_text(json.dumps(res))
    campaign.main(["--results", str(path), "--method", "iFSQ", "--env-steps", "7", "--csv", str(out)])
    (saved,) = campaign.csv.DictReader(out.open())
    assert (saved["full_cr_lo"], saved["full_cr_hi"], saved["fall_recovery_cr_lo"]) == ("0.0", "100.0", "")
    assert out.with_suffix(".png").stat().st_size > 1000
    with pytest.raises(ValueError, match="no window"):
        campaign.bootstrap.cr_interval({})


def test_previous_gives_the_paired_increment(tmp_path):
    """--previous: the paired difference from the last increment's tracker in the same results. Window x:
    both complete it; window y (two draws): the new tracker fails both, the old one completes half of each.
    CR 33.3 vs 66.7 % -> -33.33 points; resamples {x,x}, {x,y}, {y,y} give 0, -33.3, -50: bounds -50 and 0."""
    res = _results(0.5, 0.4)
    res["methods"].append("Old")
    clip = {"set": "full", "push": 0.0, "frames": 100}
    res["clips"] = [dict(clip, method=m, clip=w, cr=v) for m, w, v in
                    (("iFSQ", "x", 1.0), ("iFSQ", "y", 0.0), ("iFSQ", "y", 0.0),
                     ("Old", "x", 1.0), ("Old", "y", 0.5), ("Old", "y", 0.5))]
    row = campaign.row_of(res, "iFSQ", previous="Old")
    assert row["previous"] == "Old" and row["full_cr_delta"] == pytest.approx(-33.33)
    assert (row["full_cr_delta_lo"], row["full_cr_delta_hi"]) == (-50.0, 0.0)
    assert "fall_recovery_cr_delta" not in row and campaign.row_of(res, "iFSQ")["previous"] == ""
    with pytest.raises(ValueError, match="method 'Gone' not in the results"):
        campaign.row_of(res, "iFSQ", previous="Gone")
