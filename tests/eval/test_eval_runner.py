"""The parallel episode runner: determinism across worker counts, resume, failures."""

from __future__ import annotations

import json

import pytest

from edar_rl.eval.runner import (
    DETERMINISTIC_FIELDS,
    EpisodeFailedError,
    EpisodeLog,
    EpisodeSpec,
    run_episodes,
    specs_from,
)

from _eval_standins import GoalSeeker, StandInFactory, goal_seeker_factory


def _det(records):
    return [{k: r.get(k) for k in DETERMINISTIC_FIELDS} for r in records]


SPECS = specs_from(["task-a", "task-b", "task-c"], 4, seed=100, max_steps=50)


class TestRunEpisodes:
    def test_identical_for_1_and_2_workers(self, tmp_path):
        one = run_episodes(SPECS, StandInFactory(), policy=GoalSeeker(), num_workers=1, out_dir=tmp_path / "w1")
        two = run_episodes(
            SPECS, StandInFactory(), policy_factory=goal_seeker_factory, num_workers=2, out_dir=tmp_path / "w2"
        )
        inline = run_episodes(SPECS, StandInFactory(), policy=GoalSeeker(), num_workers=0)
        assert _det(one) == _det(two) == _det(inline)
        assert {r["worker"] for r in two} == {0, 1}  # both workers did take part
        # The stand-in is neither trivially solved nor unsolvable.
        rate = sum(r["success"] for r in one) / len(one)
        assert 0 < rate < 1
        # The JSONL holds every episode with its seed, success and length.
        lines = [json.loads(x) for x in (tmp_path / "w2" / "episodes.jsonl").read_text().splitlines()]
        assert sorted((r["task"], r["episode_index"], r["seed"]) for r in lines) == sorted(
            (s.task, s.episode_index, s.seed) for s in SPECS
        )
        assert all(isinstance(r["success"], bool) and r["length"] >= 1 for r in lines)

    def test_resume_skips_finished(self, tmp_path):
        first = run_episodes(SPECS[:5], StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path)
        # Simulate a kill mid-write: a torn last line.
        with (tmp_path / "episodes.jsonl").open("a") as f:
            f.write('{"task": "task-b", "episode_ind')
        calls = []

        class CountingFactory(StandInFactory):
            def __call__(self, task, episode_index, seed):
                calls.append((task, episode_index))
                return super().__call__(task, episode_index, seed)

        full = run_episodes(SPECS, CountingFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path)
        assert sorted(calls) == sorted(s.key for s in SPECS[5:])
        assert _det(full[:5]) == _det(first) or _det([r for r in full if (r["task"], r["episode_index"]) in
                                                       {s.key for s in SPECS[:5]}]) == _det(first)
        assert len(EpisodeLog(tmp_path / "episodes.jsonl").load()) == len(SPECS)
        again = run_episodes(SPECS, CountingFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path)
        assert len(calls) == len(SPECS) - 5  # nothing re-run
        assert _det(again) == _det(full)

    def test_protocol_mismatch_raises(self, tmp_path):
        run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path,
                     protocol={"seed": 1})
        with pytest.raises(ValueError, match="different evaluation.*seed"):
            run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path,
                         protocol={"seed": 2})
        run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path,
                     protocol={"seed": 2}, overwrite=True)

    def test_env_error_reports_task_and_seed_keeps_others(self, tmp_path):
        specs = SPECS[:3] + [EpisodeSpec("raises", 0, seed=7, max_steps=50)]
        with pytest.raises(EpisodeFailedError, match=r"task='raises' episode_index=0 seed=7 failed 2 time") as e:
            run_episodes(specs, StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path)
        assert "stand-in env failure" in str(e.value)
        kept = EpisodeLog(tmp_path / "episodes.jsonl").load()
        assert set(kept) == {s.key for s in SPECS[:3]}

    def test_recorded_error_is_rerun_on_resume(self, tmp_path):
        specs = [EpisodeSpec("flaky", 1, seed=3, max_steps=50)]
        first = run_episodes(specs, StandInFactory(marker_dir=tmp_path), policy=GoalSeeker(), num_workers=0,
                             out_dir=tmp_path / "run", max_retries=0, on_error="record")
        assert "stand-in env fails once" in first[0]["error"] and first[0]["success"] is False
        again = run_episodes(specs, StandInFactory(marker_dir=tmp_path), policy=GoalSeeker(), num_workers=0,
                             out_dir=tmp_path / "run", max_retries=0, on_error="record")
        assert "error" not in again[0]
        assert "error" not in EpisodeLog(tmp_path / "run" / "episodes.jsonl").load()[("flaky", 1)]

    def test_retry_once_then_succeed(self, tmp_path):
        specs = [EpisodeSpec("flaky", 0, seed=3, max_steps=50)]
        rec = run_episodes(specs, StandInFactory(marker_dir=tmp_path), policy=GoalSeeker(), num_workers=0)
        assert rec[0]["attempts"] == 2 and "error" not in rec[0]

    @pytest.mark.slow
    def test_worker_death_and_timeout_are_reported(self, tmp_path):
        # The genuine episodes and the dying one run beside each other under a timeout no loaded
        # machine reaches; the hanging episode then runs alone, resumed on the same out_dir, under
        # a short one, so only it can time out.
        dies = EpisodeSpec("dies", 0, seed=11, max_steps=50)
        hangs = EpisodeSpec("hangs", 0, seed=12, max_steps=50)
        common = dict(policy=GoalSeeker(), num_workers=2, out_dir=tmp_path, max_retries=0, on_error="record")
        first = run_episodes(SPECS[:4] + [dies], StandInFactory(), episode_timeout_s=600.0, **common)
        recs = run_episodes(SPECS[:4] + [hangs], StandInFactory(), episode_timeout_s=4.0, **common)
        by = {(r["task"], r["episode_index"]): r for r in first + recs}
        assert all(by[s.key]["attempts"] == 1 and "error" not in by[s.key] for s in SPECS[:4])
        assert "died (exit code 3)" in by[("dies", 0)]["error"] and by[("dies", 0)]["attempts"] == 1
        assert "episode_timeout_s=4" in by[("hangs", 0)]["error"]
        assert by[("dies", 0)]["success"] is False
        ok = run_episodes(SPECS[:4], StandInFactory(), policy=GoalSeeker(), num_workers=0)
        assert _det([by[s.key] for s in SPECS[:4]]) == _det(ok)

    @pytest.mark.slow
    def test_worker_death_raises_with_task_and_seed(self):
        specs = [EpisodeSpec("dies", 2, seed=5, max_steps=50)]
        with pytest.raises(EpisodeFailedError, match=r"(?s)task='dies' episode_index=2 seed=5.*died"):
            run_episodes(specs, StandInFactory(), policy=GoalSeeker(), num_workers=1, max_retries=0)

    def test_videos_and_progress(self, tmp_path):
        import imageio.v2 as imageio

        recs = run_episodes(SPECS[:2], StandInFactory(render=True), policy=GoalSeeker(), num_workers=0,
                            out_dir=tmp_path, video_episodes=[SPECS[1].key], progress=True)
        assert "video" not in recs[0]
        frames = imageio.mimread(recs[1]["video"])
        assert len(frames) == recs[1]["length"] + 1  # every observation, the final one included
        assert frames[0].shape[:2] == (8, 16)  # two 8x8 views side by side
        # an env without images: the episode's result is kept, the video failure is recorded beside it
        (rec,) = run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), num_workers=0, out_dir=tmp_path / "b",
                              video_episodes=[SPECS[0].key], max_retries=0)
        assert "error" not in rec and rec["attempts"] == 1 and "video" not in rec
        assert "Video requested" in rec["video_error"] and "rendering on" in rec["video_error"]
        with pytest.raises(ValueError, match="needs out_dir"):
            run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), video_episodes=[SPECS[0].key])

    def test_argument_errors(self, monkeypatch):
        from edar_rl.eval import runner

        with pytest.raises(ValueError, match="exactly one of policy"):
            run_episodes(SPECS, StandInFactory())
        with pytest.raises(ValueError, match="Duplicate"):
            run_episodes(SPECS + SPECS[:1], StandInFactory(), policy=GoalSeeker())
        monkeypatch.setattr(runner, "_has_ray", False)  # as on an install without the [ray] extra
        with pytest.raises(ValueError, match=r'needs Ray.*pip install "torch==2\.13\.0" -e "\.\[ray\]"'):
            run_episodes(SPECS[:1], StandInFactory(), policy=GoalSeeker(), backend="ray")
