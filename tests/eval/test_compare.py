import json
import math
from pathlib import Path

import pytest

from palm.eval.compare import compare, load_results, main, paired_difference

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


def test_paired_difference_pairs_the_seeds_both_ran():
    a = {0: 1, 1: 2, 2: 0, 3: 6}
    b = {0: 3, 1: 2, 2: 1, 5: 4}  # seed 3 only in A, 5 only in B: neither is counted
    r = paired_difference(a, b)
    assert (r["n"], r["a"], r["b"], r["b_better"], r["a_better"]) == (3, 1.0, 2.0, 2, 0)
    assert r["diff"] == pytest.approx(1.0)
    assert r["se"] == pytest.approx(math.sqrt(1.0) / math.sqrt(3))  # differences 2, 0, 1: sd 1
    with pytest.raises(ValueError, match="share no seed"):
        paired_difference({0: 1}, {1: 1})


def test_compare_reads_palm_eval_results_and_reproduces_the_readme_figures(capsys):
    # the stage-5 progress ablation in the README: 1.08 against 1.88, paired -0.80, SE 0.22
    stage5, ablation = (
        str(RESULTS / "fruit-tiny-cnn-history2-noise0.5"),
        str(RESULTS / "fruit-tiny-cnn-history2-no-progress"),
    )
    r = compare(load_results(stage5), load_results(Path(ablation) / "results.json"))["none"]
    assert r["n"] == 100 and round(r["a"], 2) == 1.88 and round(r["b"], 2) == 1.08
    assert round(r["diff"], 2) == -0.80 and round(r["se"], 2) == 0.22
    assert main([stage5, ablation]) == 0
    assert "| none | 100 | 1.88 | 1.08 | -0.80 | 0.22 | -3.6 |" in capsys.readouterr().out


def test_compare_names_what_it_expected(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing"), str(RESULTS / "fruit-tiny")])
    assert "missing: expected a palm-eval output folder or its results.json" in capsys.readouterr().err
    run = {"conditions": {"lighting": {"episodes_detail": [{"seed": 0, "completed": 1}]}}}
    (tmp_path / "results.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="no condition in common"):
        compare(load_results(tmp_path), load_results(RESULTS / "fruit-tiny"))


def test_compare_pools_runs_over_other_seeds(tmp_path, capsys):
    # the README's 200-seed figure for v5 against v4: 2.405 against 2.105 (printed 2.40, 2.10), paired +0.30, SE 0.18
    v4, v5 = (
        f"{RESULTS / name},{RESULTS / name}-seeds100-199"
        for name in ("fruit-tiny-cnn-history2-800-shipped", "fruit-tiny-cnn-turn-within-repeat3")
    )
    assert main([v4, v5]) == 0
    assert "| none | 200 | 2.10 | 2.40 | +0.30 | 0.18 | +1.7 | 91 / 70 |" in capsys.readouterr().out
    twice = f"{RESULTS / 'fruit-tiny-cnn-history2-800-shipped'},{RESULTS / 'fruit-tiny-cnn-history2-800-shipped'}"
    with pytest.raises(SystemExit):  # the same seeds twice are not other seeds
        main([twice, v5])
    assert "are in an earlier run too" in capsys.readouterr().err
