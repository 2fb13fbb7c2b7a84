"""edar_rl.context: ContextSpec (JSON round trip, the benchmark's state segments) and prepare_context."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from edar_rl import keys as K
from edar_rl.context import ContextSpec, prepare_context


class TestContextSpec:
    def test_round_trip_through_json(self):
        import json

        spec = ContextSpec(kind="images", camera_names=["a", "b"], image_size=32, encoder="offline",
                           encoder_kwargs={"token_grid": 2}, segments=[[0, 4], [4, 11]])
        again = ContextSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
        assert again == spec
        assert again.camera_names == ("a", "b") and again.segments == ((0, 4), (4, 11))

    def test_unknown_kind(self):
        with pytest.raises(ValueError, match="'sim_state' or 'images'"):
            ContextSpec(kind="pixels")

    def test_sim_state_has_no_image_encoder(self):
        assert ContextSpec(kind="sim_state").image_encoder is None

    def test_segments_follow_the_benchmark_of_the_data(self, tmp_path):
        import json

        from edar_rl.vision import CALVIN_STATE_SEGMENTS, METAWORLD_STATE_SEGMENTS, state_segments_for

        def dataset(source):
            folder = tmp_path / source
            folder.mkdir(exist_ok=True)
            (folder / "meta.json").write_text(json.dumps({"source": source}))
            return folder

        # CALVIN's 39-d state: end effector, arm, articulated scene, three blocks -- not Meta-World's cut
        calvin = ContextSpec.for_dataset(dataset("calvin"), kind="sim_state")
        assert calvin.segments == CALVIN_STATE_SEGMENTS != METAWORLD_STATE_SEGMENTS
        assert [b - a for a, b in calvin.segments] == [7, 8, 6, 6, 6, 6]
        assert calvin.segments[-1][1] == 39 and all(a == b for (_, a), (b, _) in zip(calvin.segments, calvin.segments[1:]))
        assert ContextSpec.for_dataset(dataset("metaworld")).segments == METAWORLD_STATE_SEGMENTS
        assert ContextSpec.for_dataset(dataset("synthetic")).segments == METAWORLD_STATE_SEGMENTS  # the default
        assert ContextSpec.for_dataset(dataset("calvin"), segments=[[0, 39]]).segments == ((0, 39),)
        tokens = calvin.state_tokens(state_key="s")(TensorDict({"s": torch.randn(2, 39)}, [2]))
        assert tokens.get(K.VISUAL_TOKENS_KEY).shape == (2, 6, 8)
        with pytest.raises(ValueError, match="No entity layout.*'libero'.*segments="):
            state_segments_for("libero")


class TestPrepareContext:
    def test_prepare_context_leaves_image_tokens(self):
        td = TensorDict({K.VISUAL_TOKENS_KEY: torch.ones(2, 3, 5), K.FUTURE_VISUAL_TOKENS_KEY: torch.ones(2, 3, 5)}, [2])
        out = prepare_context(td.clone(), ContextSpec(kind="images"))
        assert (out == td).all()


class TestStateExtra:
    def test_option_round_trip_and_errors(self, tmp_path):
        import json

        from types import SimpleNamespace

        from edar_rl.context import check_context
        from edar_rl.errors import UserValueError

        spec = ContextSpec.from_config({"kind": "images", "state_extra": [[36, 39]]})
        assert spec.state_extra == ((36, 39),) and spec.state_extra_dim == 3
        assert ContextSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
        old = {k: v for k, v in spec.to_dict().items() if k != "state_extra"}  # a checkpoint from before
        assert ContextSpec.from_dict(old).state_extra == ()
        with pytest.raises(ValueError, match="state_extra must be"):
            ContextSpec(state_extra=((5, 2),))
        meta = SimpleNamespace(views=["corner", "corner2"], image_size=[64, 64], sim_state_dim=0)  # check_context reads these
        with pytest.raises(UserValueError, match=r"state_extra=\[\[36, 39\]\].*0-d simulator state"):
            check_context(ContextSpec(kind="images", camera_names=("corner", "corner2"), state_extra=((36, 39),)),
                          meta)

    def test_prepare_context_appends_the_normalised_ranges(self):
        td = TensorDict({K.VISUAL_TOKENS_KEY: torch.ones(2, 3, 5), K.STATE_NORM_KEY: torch.zeros(2, 4),
                         K.SIM_STATE_NORM_KEY: torch.arange(78.0).reshape(2, 39)}, [2])
        out = prepare_context(td.clone(), ContextSpec(kind="images", state_extra=((36, 39), (0, 1))))
        assert torch.equal(out.get(K.STATE_NORM_KEY)[0], torch.tensor([0, 0, 0, 0, 36.0, 37, 38, 0]))


class TestGoalMarker:
    def test_must_match_the_dataset_rendering(self):
        from types import SimpleNamespace

        from edar_rl.context import check_context
        from edar_rl.errors import UserValueError

        views = ("corner", "corner2")
        meta = SimpleNamespace(views=list(views), image_size=[64, 64], sim_state_dim=39,
                               collection={"goal_marker_size": 0.05})
        check_context(ContextSpec(kind="images", camera_names=views, goal_marker_size=0.05), meta)
        with pytest.raises(UserValueError, match="goal_marker_size=0.0 but the dataset was rendered with goal markers of 0.05"):
            check_context(ContextSpec(kind="images", camera_names=views), meta)
        assert ContextSpec.from_config({"kind": "images", "goal_marker_size": 0.05}).goal_marker_size == 0.05
        old = {k: v for k, v in ContextSpec().to_dict().items() if k != "goal_marker_size"}
        assert ContextSpec.from_dict(old).goal_marker_size == 0.0
