"""eval/mjx_agreement.py's rows on hand-made results (the slow CPU-vs-MJX tests rely on these fields)."""

from eval import mjx_agreement


def _rows(crs, stopped):
    errs = dict(joint_err=1.0, height_err=0.1, ori_err=0.2, linvel_err=0.3)
    return [dict(set="full", push=1.0, method="m", clip=f"w{i}", repeat=0, cr=c, frames=100, stopped=s, **errs)
            for i, (c, s) in enumerate(zip(crs, stopped))]


def test_fall_flips_count_windows_stopped_in_one_simulator_only():
    cpu = _rows([1.0, 0.5, 0.4, 1.0], [False, True, True, False])
    mjx = _rows([1.0, 0.6, 1.0, 0.7], [False, True, False, True])
    (r,) = mjx_agreement.compare(cpu, mjx, window_tol=10.0)
    assert (r["stopped_cpu"], r["stopped_mjx"], r["fall_flips"]) == (2, 2, 2)  # same counts, two windows swapped
    assert r["windows_over_tol"] == 2 and abs(r["window_max_abs"] - 60.0) < 1e-9
    assert abs(r["delta"] - 100 * (3.3 - 2.9) / 4) < 1e-9
    assert mjx_agreement.table([r], 10.0).splitlines()[-1].endswith("| 2 / 2 | 2 |")
