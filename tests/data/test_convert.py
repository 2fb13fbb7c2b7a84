"""edar_rl.data.convert: format detection, one converter entry point, and the hint a non-converted folder gets."""

from __future__ import annotations

import importlib.util
import json

import pytest

from edar_rl.data.convert import convert_dataset, convert_hint, detect_format
from edar_rl.data.format import EdarDataset
from edar_rl.data.synthetic import write_synthetic_dataset

from test_calvin import write_calvin

_has_h5py = importlib.util.find_spec("h5py") is not None


def lerobot_folder(root):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10}))
    return root


class TestDetect:
    def test_formats(self, tmp_path):
        assert detect_format(lerobot_folder(tmp_path / "lerobot")) == "lerobot"
        write_calvin(tmp_path / "task_D_D" / "training")
        assert detect_format(tmp_path / "task_D_D" / "training") == "calvin"
        assert detect_format(tmp_path / "task_D_D") == "calvin"  # the dataset root: its training split
        (tmp_path / "libero").mkdir()
        (tmp_path / "libero" / "a_demo.hdf5").touch()
        assert detect_format(tmp_path / "libero") == detect_format(tmp_path / "libero" / "a_demo.hdf5") == "libero"
        ours = write_synthetic_dataset(tmp_path / "ours")
        assert detect_format(ours) is None and detect_format(tmp_path / "nowhere") is None

    def test_a_non_converted_folder_names_the_command(self, tmp_path):
        folder = lerobot_folder(tmp_path / "libero_10_lerobot")
        assert convert_hint(folder) == (
            f"it is a lerobot dataset: convert it first with `edar-rl convert src={folder} "
            "out_dir=data/libero_10_lerobot`"
        )
        with pytest.raises(FileNotFoundError, match="it is a lerobot dataset.*edar-rl convert src="):
            EdarDataset(folder)
        with pytest.raises(FileNotFoundError, match="edar-rl collect"):
            EdarDataset(tmp_path)  # nothing recognisable: the generic hint


class TestConvertDataset:
    def test_calvin_root_and_options(self, tmp_path):
        write_calvin(tmp_path / "task_D_D" / "training")
        out = convert_dataset(tmp_path / "task_D_D", tmp_path / "ds", image_size=16, max_episodes=2, camera_keys=None)
        ds = EdarDataset(out)
        assert ds.meta.source == "calvin" and ds.num_episodes == 2 and ds.meta.image_size == [16, 16]
        with pytest.raises(ValueError, match=r"\['camera_keys'\] do not apply to calvin data"):
            convert_dataset(tmp_path / "task_D_D", tmp_path / "ds2", camera_keys=["x"])

    @pytest.mark.skipif(not _has_h5py, reason="h5py comes with the libero and test extras")
    def test_libero_folder(self, tmp_path):
        from test_libero import write_libero

        (tmp_path / "suite").mkdir()
        write_libero(tmp_path / "suite" / "pick_up_the_bowl_demo.hdf5", "pick up the bowl")
        ds = EdarDataset(convert_dataset(tmp_path / "suite", tmp_path / "ds"))
        assert ds.meta.source == "libero" and ds.meta.instructions == ["pick up the bowl"]

    def test_refusals(self, tmp_path):
        ours = write_synthetic_dataset(tmp_path / "ours")
        with pytest.raises(ValueError, match="is an edar_rl dataset already"):
            convert_dataset(ours, tmp_path / "x")
        with pytest.raises(ValueError, match="no format we know.*format=lerobot"):
            convert_dataset(tmp_path, tmp_path / "x")
        with pytest.raises(ValueError, match="Unknown dataset format 'rlds'"):
            convert_dataset(ours, tmp_path / "x", format="rlds")
