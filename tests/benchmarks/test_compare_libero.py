"""The LIBERO comparison harness: the paper-layout table and the paper's numbers (no simulator), and the whole
harness at toy size where LIBERO installs (collection, two rows, evaluation, reports, resume)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import compare_libero as cl  # noqa: E402
from benchmarks import compare_metaworld as cm  # noqa: E402

_has_libero = importlib.util.find_spec("libero") is not None


def _records():
    return [{"variant": v, "seed": s, "per_task": {"libero_object/0": r, "libero_object/1": 1 - r},
             "per_group": {"libero_object": 0.5}, "groups_mean": 0.5}
            for v in ("raw_chunk", "mlp") for s, r in enumerate([0.25, 0.75])]


class TestPaperLayout:
    def test_columns_only_the_suites_run_are_filled_and_the_paper_rows_are_theirs(self):
        md = cl.paper_layout_table(cm.aggregate_cells(_records()))
        lines = md.splitlines()
        assert lines[0] == "| Method | Spatial | Object | Goal | Long | Avg. | seeds |"
        assert lines[2] == "| Raw action chunks | – | 50.0 ± 0.0 | – | – | 50.0 ± 0.0 | 2 |"
        assert lines[3] == "| MLP chunked BC (peer) | – | 50.0 ± 0.0 | – | – | 50.0 ± 0.0 | 2 |"
        assert "theirs: SmolVLA backbone, 100k steps, human demonstrations" in lines[4]
        # the raw-chunk row's counterpart only (the MLP peer has no paper row)
        assert lines[5] == "| SmolVLA (paper) | 90.0 | 96.0 | 92.0 | 71.0 | 87.3 | – |"
        assert len([ln for ln in lines if "(paper)" in ln]) == 1
        assert "on the suites run (libero_object)" in md and "not the paper's four-suite average" in md

    def test_the_paper_numbers(self):
        # edar-paper.tex, Table "Comparison on LIBERO" (SmolVLA block) and the ablation table's (b)
        assert cl.PAPER_LIBERO["SmolVLA-VAE"] == {"libero_spatial": 90.8, "libero_object": 97.6, "libero_goal": 92.8,
                                                   "libero_10": 75.0, "avg": 89.1}
        assert cl.PAPER_LIBERO["SmolVLA-EDAR"] == {"libero_spatial": 94.6, "libero_object": 98.0,
                                                    "libero_goal": 93.8, "libero_10": 80.6, "avg": 91.8}
        assert cl.PAPER_LIBERO["SmolVLA-EDAR w/o future pred."]["avg"] == 90.1
        assert set(cl.PAPER_ROWS) <= set(cm.VARIANTS) and "mlp" not in cl.PAPER_ROWS
        md = cl.paper_layout_table(cm.aggregate_cells([{**r, "variant": "edar"} for r in _records()]))
        assert "| SmolVLA-EDAR (paper) | 94.6 | 98.0 | 93.8 | 80.6 | 91.8 | – |" in md

    def test_markdown_has_the_per_task_table(self):
        md = cl.comparison_markdown(cm.aggregate_cells(_records()), title="t", notes="n")
        assert md.startswith("# t\n\nn\n") and "| Method | libero_object/0 | libero_object/1 |" in md

    def test_refusals_before_any_work(self, tmp_path):
        with pytest.raises(ValueError, match=r"unknown variants \['vae'\]"):
            cl.run_comparison(out=tmp_path, variants=["vae"])
        with pytest.raises(ValueError, match=r"unknown LIBERO suite 'libero_objet' .*did you mean 'libero_object'"):
            cl.run_comparison(out=tmp_path, suites=["libero_objet"])
        with pytest.raises(ValueError, match="--episodes-per-task 30 is out of range — pass 1 to 25"):
            cl.run_comparison(out=tmp_path, episodes_per_task=30)
        assert not list(tmp_path.iterdir())


@pytest.mark.libero
@pytest.mark.slow
@pytest.mark.skipif(not _has_libero, reason="needs LIBERO (the libero extra)")
def test_toy_comparison_end_to_end(tmp_path):
    from edar_rl.data.format import EdarDataset
    from edar_rl.envs.libs.libero_state import LIBERO_PRIVILEGED_DIM

    out = tmp_path / "cmp"
    kwargs = dict(out=out, scale="toy", task_ids=[0], seeds=[0], variants=["raw_chunk", "mlp"], eval_workers=0, jobs=1)
    res = cl.run_comparison(**kwargs)
    meta = EdarDataset(out / "data").meta
    assert meta.sim_state_dim == LIBERO_PRIVILEGED_DIM and meta.views == []  # privileged state, nothing rendered
    assert meta.collection["first_init_state"] == cl.FIRST_DEMO_INIT_STATE
    for v in ("raw_chunk", "mlp"):
        cell = json.loads((out / "cells" / v / "seed0" / "cell.json").read_text())
        assert cell["num_episodes"] == 1 and cell["errors"] == 0 and set(cell["per_group"]) == {"libero_object"}
        assert cell["per_task"].keys() == {"libero_object/0"} and cell["timings"]["eval_cpu_s"] > 0
    assert set(res["aggregate"]) == {"raw_chunk", "mlp"} and res["paired"]["raw_chunk"]["mlp"]["num_units"] == 1
    md = (out / "results.md").read_text()
    assert "| Method | Spatial | Object | Goal | Long | Avg. | seeds |" in md and "| SmolVLA (paper) |" in md
    assert "### Against Raw action chunks" in md and "libero_object: tasks [0]" in md
    assert (out / "results.png").stat().st_size > 0
    config = json.loads((out / "results.json").read_text())["config"]
    assert config["context"] == "libero_state"
    # the notes state the composed budgets, the scale's and the user's overrides together
    toy = cl.SCALES["toy"]
    assert f"stage 2 {config['budgets']['stage2_steps']} steps at batch" in md
    assert f"policy_optim.steps={config['budgets']['stage2_steps']}" in toy["policy"]
    # a rerun resumes: every cell is done, the reports are rebuilt
    again = cl.run_comparison(**kwargs, report_only=True)
    assert again["aggregate"] == json.loads(json.dumps(res["aggregate"]))
