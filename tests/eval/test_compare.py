import json
import math
from pathlib import Path

import pytest

from palm.eval.compare import (
    compare,
    completed_by_seed,
    load_pooled,
    load_results,
    main,
    paired_difference,
    pooled_table,
)
from palm.eval.metrics import MODES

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
    # the stage-5 progress ablation in docs/fruit-tiny.md: 1.08 against 1.88, paired -0.80, SE 0.22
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
    # docs/fruit-tiny.md: v5 against v4 over 200 seeds, 2.405 against 2.105 (printed 2.40, 2.10), paired +0.30, SE 0.18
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


def _run(tmp_path, name: str, noise_seed: int, completed: dict[int, int], failures=()) -> str:
    episodes = [
        {"seed": s, "completed": c, "subtasks": 6, "failures": {m: [{}] if m in failures else [] for m in MODES}}
        for s, c in completed.items()
    ]
    (tmp_path / name).mkdir()
    (tmp_path / name / "results.json").write_text(
        json.dumps({"noise_seed": noise_seed, "conditions": {"none": {"episodes_detail": episodes}}})
    )
    return str(tmp_path / name)


def test_compare_pools_noise_draws_of_the_same_seeds_as_their_mean(tmp_path, capsys):
    a0 = _run(tmp_path, "a0", 0, {0: 2, 1: 0, 2: 6})
    a1 = _run(tmp_path, "a1", 1, {0: 4, 1: 0, 2: 3})  # another draw on the same layouts
    b = _run(tmp_path, "b", 0, {0: 3, 1: 1, 2: 6}, failures=("repeat",))
    a = load_pooled(f"{a0},{a1}")
    assert completed_by_seed(a, "none") == {0: 3.0, 1: 0.0, 2: 4.5}
    r = paired_difference(completed_by_seed(a, "none"), completed_by_seed(load_pooled(b), "none"))
    assert (r["n"], r["a"], r["diff"], r["b_better"], r["a_better"]) == (3, 2.5, pytest.approx(2.5 / 3), 2, 0)
    t = pooled_table(a, "none")
    assert (t["episodes"], t["seeds"], t["draws"]) == (6, 3, 2) and t["avg_len"] == pytest.approx(15 / 6)
    assert t["in_a_row"][1] == pytest.approx(4 / 6) and t["in_a_row"][6] == pytest.approx(1 / 6)
    assert main([f"{a0},{a1}", b, "--table"]) == 0
    out = capsys.readouterr().out
    assert "| none | 3 | 2.50 | 3.33 | +0.83 |" in out
    assert "| A | none | 6 (3 x 2) | 66.7% |" in out and "| B | none | 3 (3 x 1) |" in out
    assert "| 2.50 | 0% | 0% | 0% | 0% |" in out and "| 3.33 | 100% | 0% | 0% | 0% |" in out
    with pytest.raises(SystemExit):  # the same draw of the same seeds twice is neither
        main([f"{a0},{a1},{a1}", b])
    assert "with noise draw 1 are in an earlier run too" in capsys.readouterr().err
