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
