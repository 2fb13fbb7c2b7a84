"""The HuggingFace LIBERO dataset's path: its view names mapped onto LIBERO's cameras, stored, checked before training."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pyarrow")

from _hf_libero import view_image, write_hf_libero  # noqa: E402

from edar_rl.context import ContextSpec, check_context  # noqa: E402
from edar_rl.data.format import EdarDataset  # noqa: E402
from edar_rl.data.lerobot import LeRobotLocalReader, convert_lerobot  # noqa: E402
from edar_rl.envs.cameras import check_views, dataset_benchmark, env_cameras, split_views  # noqa: E402
from edar_rl.errors import UserError  # noqa: E402
from edar_rl.keys import ACTION_KEY, IMAGE_KEY, STATE_KEY  # noqa: E402

CAMERAS = ["agentview", "robot0_eye_in_hand"]


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
@pytest.mark.parametrize("wrist", ["image2", "wrist_image"])
def test_both_namings_convert_to_the_cameras_bit_exact(tmp_path, version, wrist):
    truth = write_hf_libero(tmp_path / "hf", version=version, wrist=wrist)
    ds = EdarDataset(convert_lerobot(tmp_path / "hf", tmp_path / "ds"))
    m = ds.meta
    assert m.views == CAMERAS and m.benchmark == "libero" and dataset_benchmark(m) == "libero"
    assert m.view_mapping == {"image": "agentview", wrist: "robot0_eye_in_hand"}
    assert m.instructions == truth["tasks"] and [e.length for e in m.episodes] == truth["lengths"] and m.fps == 10
    assert torch.equal(ds.frames[STATE_KEY], torch.from_numpy(truth["state"]))
    assert torch.equal(ds.frames[ACTION_KEY], torch.from_numpy(truth["action"]))
    # PNG is lossless and the images are upright already: no flip, every pixel as written
    images = ds.frames[IMAGE_KEY]
    for frame in (0, 6, 11):
        for view in (0, 1):
            want = torch.from_numpy(view_image(view, frame, truth["size"])).permute(2, 0, 1)
            assert torch.equal(images[frame, view], want), (frame, view)
    check_context(ContextSpec(kind="images", camera_names=tuple(CAMERAS), image_size=32), m, where="ds")


class TestViewMapping:
    def test_explicit_mapping_and_a_list(self, tmp_path):
        write_hf_libero(tmp_path / "hf")
        reader = LeRobotLocalReader(tmp_path / "hf", views={"observation.images.image2": "robot0_eye_in_hand"})
        assert reader.camera_keys == ["observation.images.image2"] and reader.view_names == ["robot0_eye_in_hand"]
        assert reader.view_mapping == {"image2": "robot0_eye_in_hand"}
        # a list selects views and keeps LeRobot's names; evaluation still reads them as LIBERO's cameras
        kept = LeRobotLocalReader(tmp_path / "hf", views=["image", "image2"])
        assert kept.view_names == ["image", "image2"] and kept.benchmark == "libero"
        assert env_cameras("libero", kept.view_names) == tuple(CAMERAS)

    def test_mistakes_name_the_mapping_key(self, tmp_path):
        write_hf_libero(tmp_path / "hf")
        with pytest.raises(UserError, match=r"view 'wrist' of .*\(views.image2=wrist\) is not a LIBERO camera.*"
                                            r"views=\{image: agentview, image2: robot0_eye_in_hand\}"):
            LeRobotLocalReader(tmp_path / "hf", views={"image": "agentview", "image2": "wrist"})
        with pytest.raises(KeyError, match=r"views.image3 is not a view of .*its views: \['image', 'image2'\]"):
            LeRobotLocalReader(tmp_path / "hf", views={"image": "agentview", "image3": "robot0_eye_in_hand"})
        with pytest.raises(ValueError, match="names two views"):
            LeRobotLocalReader(tmp_path / "hf", views={"image": "agentview", "image2": "agentview"})
        with pytest.raises(ValueError, match="camera_keys and views both"):
            LeRobotLocalReader(tmp_path / "hf", views=["image"], camera_keys=["observation.images.image"])
        assert not (tmp_path / "ds").exists()

    def test_other_datasets_keep_their_names(self, tmp_path):
        write_hf_libero(tmp_path / "hf")
        reader = LeRobotLocalReader(tmp_path / "hf", views={"image": "top", "image2": "wrist"}, benchmark="none")
        assert reader.view_names == ["top", "wrist"] and reader.benchmark == "none"


class TestCheckViews:
    def test_before_training(self, tmp_path):
        write_hf_libero(tmp_path / "hf")
        meta = EdarDataset(convert_lerobot(tmp_path / "hf", tmp_path / "ds")).meta
        meta.views, meta.view_mapping = ["agentview", "wrist"], {"image": "agentview", "image2": "wrist"}
        spec = ContextSpec(kind="images", camera_names=("agentview", "wrist"), image_size=32)
        with pytest.raises(ValueError, match=r"view 'wrist' of data/x \(views.image2=wrist\) is not a LIBERO camera"):
            check_context(spec, meta, where="data/x")
        # a dataset converted before the mapping existed: LeRobot's names, read as the cameras
        meta.views, meta.view_mapping, meta.benchmark = ["image", "image2"], {}, None
        check_context(ContextSpec(kind="images", camera_names=("image", "image2"), image_size=32), meta, where="x")

    def test_agent_views(self):
        assert check_views("libero", ["image", "wrist_image"], where="the agent") == tuple(CAMERAS)
        assert check_views("metaworld", ["anything"], where="the agent") == ("anything",)  # its env checks
        with pytest.raises(ValueError, match=r"view 'image3' of the agent is not a LIBERO camera.*image3: <camera>"):
            check_views("libero", ["image", "image3"], where="the agent")
        with pytest.raises(ValueError, match=r"\['robot0_eye_in_hand'\] twice"):
            check_views("libero", ["image2", "wrist_image"], where="the agent")
        with pytest.raises(ValueError, match="not a CALVIN camera"):
            check_views("calvin", ["static", "tactile"], where="the agent")
        assert split_views(["rgb_static"], lambda s: s[4:]) == (["rgb_static"], ["static"])


def test_calvin_stores_its_mapping(tmp_path):
    from test_calvin import write_calvin

    from edar_rl.data.calvin import convert_calvin

    write_calvin(tmp_path / "training")
    meta = EdarDataset(convert_calvin(tmp_path / "training", tmp_path / "ds", image_size=16, max_episodes=1)).meta
    assert meta.view_mapping == {"rgb_static": "static", "rgb_gripper": "gripper"} and meta.benchmark == "calvin"
    with pytest.raises(ValueError, match=r"\(views.rgb_gripper=wrist\) is not a CALVIN camera"):
        convert_calvin(tmp_path / "training", tmp_path / "ds2", views={"rgb_static": "static", "rgb_gripper": "wrist"})


def test_libero_hdf5_stores_its_mapping(tmp_path):
    pytest.importorskip("h5py")
    from test_libero import write_libero

    from edar_rl.data.libero import convert_libero_hdf5

    write_libero(tmp_path / "a_demo.hdf5", "do it")
    meta = EdarDataset(convert_libero_hdf5(tmp_path / "a_demo.hdf5", tmp_path / "ds")).meta
    assert meta.view_mapping == {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}
    with pytest.raises(ValueError, match=r"\(views.eye_in_hand_rgb=wrist\) is not a LIBERO camera"):
        convert_libero_hdf5(tmp_path / "a_demo.hdf5", tmp_path / "ds2", views={"eye_in_hand_rgb": "wrist"})
