"""The comparison's paired tables: episode logs of the cells -> paired differences -> markdown."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import compare_metaworld as cm  # noqa: E402
from benchmarks import paired_report as pr  # noqa: E402

TASKS = ["reach-v3", "push-v3"]


def _cell(root: Path, variant: str, seed: int, successes: dict[str, list[int]]) -> Path:
    cell = root / variant / f"seed{seed}"
    (cell / "eval").mkdir(parents=True)
    lines = [json.dumps({"task": t, "episode_index": i, "seed": 1000 + i, "success": bool(ok)})
             for t, oks in successes.items() for i, ok in enumerate(oks)]
    # an episode beyond the plan's episodes_per_task and a task outside the plan are ignored
    lines += [json.dumps({"task": "reach-v3", "episode_index": 9, "seed": 1009, "success": True}),
              json.dumps({"task": "drawer-close-v3", "episode_index": 0, "seed": 1000, "success": True})]
    (cell / "eval" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return cell


@pytest.fixture()
def cells(tmp_path):
    raw = {"reach-v3": [1, 1, 1, 0], "push-v3": [1, 0, 1, 0]}
    edar = {"reach-v3": [0, 1, 0, 0], "push-v3": [1, 0, 1, 1]}
    return {(v, s): _cell(tmp_path, v, s, succ) for s in (0, 1)
            for v, succ in (("raw_chunk", raw), ("edar", edar), ("action_only", raw))}


def test_paired_comparisons_against_both_references(cells):
    paired = pr.paired_comparisons(cells, tasks=TASKS, episodes_per_task=4, num_resamples=200)
    assert set(paired) == {"raw_chunk", "action_only"}
    assert set(paired["raw_chunk"]) == {"edar", "action_only"} and set(paired["action_only"]) == {"raw_chunk", "edar"}
    res = paired["raw_chunk"]["edar"]
    assert res["num_units"] == 16  # 2 tasks x 4 episodes x 2 seeds
    assert res["per_group"]["easy"]["diff"] == pytest.approx(0.25 - 0.75)
    assert res["per_group"]["hard"]["diff"] == pytest.approx(0.25)
    assert res["groups_mean"]["diff"] == pytest.approx((-0.5 + 0.25) / 2)
    assert paired["raw_chunk"]["action_only"]["groups_mean"] == {"diff": 0.0, "low": 0.0, "high": 0.0, "n": 16}


def test_cells_without_logs_give_no_table(tmp_path):
    paired = pr.paired_comparisons({("raw_chunk", 0): tmp_path / "a", ("edar", 0): tmp_path / "b"},
                                   tasks=TASKS, episodes_per_task=4)
    assert paired == {}
    assert pr.paired_markdown(paired, labels={}, groups=["easy"], group_names={}) == ""


def test_comparison_markdown_has_the_paired_tables(cells):
    paired = pr.paired_comparisons(cells, tasks=TASKS, episodes_per_task=4, num_resamples=200)
    records = [{"variant": v, "seed": s, "per_task": {"reach-v3": 0.5, "push-v3": 0.5},
                "per_group": {"easy": 0.5, "medium": None, "hard": 0.5, "very_hard": None}, "groups_mean": 0.5}
               for v, s in cells]
    md = cm.comparison_markdown(cm.aggregate_cells(records), title="t", paired=paired)
    assert "### Against Raw action chunks" in md and "### Against Action-only latent" in md
    row = next(line for line in md.splitlines() if line.startswith("| EDAR (ours) | -50.0 ["))
    assert row.endswith("| 16 |") and "| +25.0 [" in row
    assert md.index("## Paired differences") < md.index("## Per task")


def test_script_compares_cells_of_different_runs(cells, capsys):
    folder = {v: next(iter(p for (vv, _), p in cells.items() if vv == v)).parent for v, _ in cells}
    paired = pr.main(["--tasks", *TASKS, "--episodes-per-task", "4", "--reference", "default",
                      "--cell", f"default={folder['raw_chunk']}", f"option={folder['edar']}"])
    assert paired["default"]["option"]["groups_mean"]["diff"] == pytest.approx((-0.5 + 0.25) / 2)
    assert "| option | -50.0 [" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not among the --cell names"):
        pr.main(["--tasks", *TASKS, "--episodes-per-task", "4", "--reference", "nope", "--cell", f"a={folder['edar']}"])
    with pytest.raises(SystemExit, match="write NAME=FOLDER"):
        pr.main(["--tasks", *TASKS, "--episodes-per-task", "4", "--reference", "a", "--cell", str(folder["edar"])])


def test_script_seeds_option(cells, capsys):
    folder = {v: next(iter(p for (vv, _), p in cells.items() if vv == v)).parent for v, _ in cells}
    base = ["--tasks", *TASKS, "--episodes-per-task", "4", "--reference", "default",
            "--cell", f"default={folder['raw_chunk']}", f"option={folder['edar']}"]
    both = pr.main(base)["default"]["option"]
    one = pr.main(base + ["--seeds", "1"])["default"]["option"]
    assert both["num_units"] == 16 and one["num_units"] == 8
    assert one["groups_mean"]["diff"] == pytest.approx(both["groups_mean"]["diff"])  # the seeds log the same outcomes
    with pytest.raises(SystemExit, match=r"--cell default: no seed 2 among its sources \(.*raw_chunk\); drop \[2\] from --seeds"):
        pr.main(base + ["--seeds", "0", "2"])


def test_rows_from_a_committed_report(cells, tmp_path, capsys):
    """NAME=results.json:VARIANT reads the report's per-episode outcomes; a NAME given twice merges its seeds."""
    folder = {v: next(iter(p for (vv, _), p in cells.items() if vv == v)).parent for v, _ in cells}
    table = pr.episode_table(cells[("edar", 0)], tasks=TASKS, episodes_per_task=4)
    assert table == [["push-v3", 0, 1], ["push-v3", 1, 0], ["push-v3", 2, 1], ["push-v3", 3, 1],
                     ["reach-v3", 0, 0], ["reach-v3", 1, 1], ["reach-v3", 2, 0], ["reach-v3", 3, 0]]
    report = tmp_path / "results.json"
    report.write_text(json.dumps({"cells": [
        {"variant": v, "seed": 0, "episodes": pr.episode_table(cells[(v, 0)], tasks=TASKS, episodes_per_task=4)}
        for v in ("raw_chunk", "edar")]}))
    base = ["--tasks", *TASKS, "--episodes-per-task", "4", "--reference", "raw"]
    from_folders = pr.main(base + ["--cell", f"raw={folder['raw_chunk']}", f"edar={folder['edar']}"])
    # seed 0 from the report, seed 1 from the folders: the same pairs as both seeds from the folders
    merged = pr.main(base + ["--cell", f"raw={report}:raw_chunk", f"edar={report}:edar",
                             f"raw={folder['raw_chunk']}", f"edar={folder['edar']}", "--seeds", "1"])
    assert merged["raw"]["edar"]["num_units"] == 8
    mixed = pr.main(base + ["--cell", f"raw={report}:raw_chunk", f"edar={report}:edar"])
    assert mixed["raw"]["edar"]["groups_mean"]["diff"] == pytest.approx(from_folders["raw"]["edar"]["groups_mean"]["diff"])
    with pytest.raises(SystemExit, match="seed 0 comes from both"):
        pr.main(base + ["--cell", f"raw={report}:raw_chunk", f"raw={folder['raw_chunk']}", f"edar={folder['edar']}"])
    with pytest.raises(SystemExit, match="no cell of row 'mlp'"):
        pr.main(base + ["--cell", f"raw={report}:mlp"])
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"cells": [{"variant": "edar", "seed": 0, "per_task": {}}]}))
    with pytest.raises(SystemExit, match="hold no per-episode outcomes .* pass the comparison's cells/<variant> folder"):
        pr.main(base + ["--cell", f"raw={old}:edar"])
    with pytest.raises(SystemExit, match="does not exist"):
        pr.main(base + ["--cell", f"raw={tmp_path / 'nope.json'}:edar"])


def test_script_groups_libero_tasks_by_suite(tmp_path):
    lib = ["libero_object/0", "libero_object/1", "libero_spatial/0"]
    for v, oks in (("a", [1, 1, 0]), ("b", [0, 1, 1])):
        ev = tmp_path / v / "seed0" / "eval"
        ev.mkdir(parents=True)
        ev.joinpath("episodes.jsonl").write_text("".join(
            json.dumps({"task": t, "episode_index": 0, "seed": 1000, "success": bool(ok)}) + "\n"
            for t, ok in zip(lib, oks)))
    paired = pr.main(["--tasks", *lib, "--episodes-per-task", "1", "--reference", "a",
                      "--cell", f"a={tmp_path / 'a'}", f"b={tmp_path / 'b'}"])["a"]["b"]
    assert paired["per_group"]["libero_object"]["diff"] == pytest.approx(-0.5)
    assert paired["per_group"]["libero_spatial"]["diff"] == pytest.approx(1.0)
    assert paired["groups_mean"]["diff"] == pytest.approx(0.25)


def test_suite_groups_keep_the_first_seen_order():
    tasks = ["libero_object/0", "libero_10/1", "libero_object/3", "libero_10/0"]
    assert pr.suite_groups(tasks) == {"libero_object": ["libero_object/0", "libero_object/3"],
                                      "libero_10": ["libero_10/1", "libero_10/0"]}
    # a suite whose name begins another's is not mixed into it
    assert pr.suite_groups(["libero_1/0", "libero_10/0"]) == {"libero_1": ["libero_1/0"], "libero_10": ["libero_10/0"]}
