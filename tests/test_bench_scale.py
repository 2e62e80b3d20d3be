"""``relume bench scale --case``: each case's stack written and fitted in a child process,
its row printed with the time linear growth from the first case would give (the first
case's time x the ratio of pixels x frames), a finite held-out error and the child's memory;
a malformed case is refused by argparse, naming it."""

import pytest

from pipeline.cli import main


@pytest.mark.slow
def test_cases_are_fitted_and_scaled_from_the_first(tmp_path, capsys):
    rc = main(["bench", "scale", "--model", "smooth", "--case", "32x24x40", "--case", "32x24x80",
               "--map-height", "16", "--work", str(tmp_path)])
    assert rc == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("smooth ")]
    # smooth <MP> MP <N> fr WxHxN | stack s, read s, fit s, linear s, peak MiB, anon, worker,
    # held-out, stack GiB
    assert [r[5] for r in rows] == ["32x24x40", "32x24x80"]
    assert rows[0][9] == "-"                                        # the baseline
    # 2x the frames; both printed to 0.1 s (the linear time from the unrounded fit time)
    assert float(rows[1][9]) == pytest.approx(2 * float(rows[0][8]), abs=0.16)
    assert all(0 < float(r[13]) < 0.2 for r in rows)                # held-out error
    assert all(float(r[10]) > 50 for r in rows)                     # peak MiB of the child
    assert (tmp_path / "24x32x40.stack").is_dir() and (tmp_path / "24x32x80.stack").is_dir()


def test_a_malformed_case_is_refused_by_name(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "scale", "--case", "1024x768"])
    assert "--case '1024x768'" in capsys.readouterr().err
