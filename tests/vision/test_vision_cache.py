"""Tests of the on-disk feature cache: round trip, keys, resume, index lookups."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, ReplayBuffer

from edar_rl.keys import EPISODE_KEY, FUTURE_VISUAL_TOKENS_KEY, IMAGE_KEY, INDEX_KEY, VISUAL_TOKENS_KEY
from edar_rl.vision import (
    CachedVisualTokens,
    CacheMismatchError,
    FeatureCache,
    RandomConvEncoder,
    build_feature_cache,
    cache_key,
)

T, M, S = 37, 2, 24  # frames, views, pixels


def _encoder(**kw) -> RandomConvEncoder:
    base = dict(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
    base.update(kw)
    return RandomConvEncoder(**base)


class CountingEncoder(RandomConvEncoder):
    """Same identity as RandomConvEncoder; counts calls, and can fail after ``fail_after`` calls."""

    def __init__(self, fail_after: int | None = None, **kw):
        base = dict(image_size=32, patch_size=8, embed_dim=16, hidden_dim=8, token_grid=2)
        base.update(kw)
        super().__init__(**base)
        self.calls, self.frames, self.fail_after = 0, 0, fail_after

    def forward(self, images):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("simulated interruption")
        self.calls += 1
        self.frames += images.shape[0]
        return super().forward(images)


def _frames(seed: int = 0, num_frames: int = T) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (num_frames, M, 3, S, S), dtype=torch.uint8, generator=gen)
    episodes = torch.arange(num_frames) // 10  # episodes of 10 frames, the last one shorter
    return TensorDict({IMAGE_KEY: images, EPISODE_KEY: episodes}, batch_size=[num_frames])


def _reference(frames: TensorDict, batch_size: int) -> torch.Tensor:
    enc = _encoder()
    images = frames.get(IMAGE_KEY)
    return torch.cat([enc(images[i : i + batch_size]) for i in range(0, images.shape[0], batch_size)])


class TestBuildFeatureCache:
    def test_round_trip_identical(self, tmp_path):
        frames = _frames()
        frames.memmap_(tmp_path / "dataset")  # the data engineer's layout: a memmap TensorDict dir
        cache = build_feature_cache(tmp_path / "dataset", _encoder(), tmp_path / "cache", batch_size=8, block_size=16, progress=False)
        assert len(cache) == T and cache.num_tokens == M * 4 and cache.embed_dim == 16
        reopened = FeatureCache.open(tmp_path / "cache", encoder=_encoder(), image_shape=(M, 3, S, S), source=frames)
        ref = _reference(frames, batch_size=8)
        assert torch.equal(reopened.tokens.clone(), ref)
        idx = torch.tensor([[3, 0], [36, 5]])
        assert torch.equal(reopened.lookup(idx), ref[idx])
        assert torch.equal(reopened.episodes.clone(), frames.get(EPISODE_KEY))
        # the storage view reads the same rows
        assert torch.equal(reopened.as_storage()[torch.tensor([1, 2])].get(VISUAL_TOKENS_KEY), ref[1:3])

    def test_manifest(self, tmp_path):
        enc = _encoder()
        build_feature_cache(_frames(), enc, tmp_path / "c", batch_size=16, progress=False)
        manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
        assert manifest["complete"] and manifest["frames_done"] == T and manifest["num_frames"] == T
        assert manifest["encoder"] == json.loads(json.dumps(enc.identity))
        assert manifest["image_shape"] == [M, 3, S, S]
        assert len(manifest["block_sha256"]) == 1 and len(manifest["source_sha256"]) == 64
        assert not list((tmp_path / "c").glob(".*.tmp")), "a temporary manifest was left behind"

    @pytest.mark.parametrize("kind", ["tensordict", "lazy_memmap_storage", "replay_buffer", "storage_dump"])
    def test_sources(self, tmp_path, kind):
        frames = _frames(num_frames=20)
        storage = LazyMemmapStorage(32, scratch_dir=tmp_path / "scratch")  # capacity > frames
        rb = ReplayBuffer(storage=storage)
        rb.extend(frames)
        source = {
            "tensordict": frames,
            "lazy_memmap_storage": storage,
            "replay_buffer": rb,
            "storage_dump": tmp_path / "dump",
        }[kind]
        if kind == "storage_dump":
            storage.dumps(tmp_path / "dump")
        cache = build_feature_cache(source, _encoder(), tmp_path / "cache", batch_size=64, progress=False)
        assert len(cache) == 20  # only the filled rows, not the capacity
        assert torch.equal(cache.tokens.clone(), _reference(frames, batch_size=64))

    def test_reuse_without_reencoding(self, tmp_path):
        frames = _frames()
        first = CountingEncoder()
        build_feature_cache(frames, first, tmp_path / "c", batch_size=8, progress=False)
        assert first.frames == T
        second = CountingEncoder()
        cache = build_feature_cache(frames, second, tmp_path / "c", batch_size=8, progress=False)
        assert second.calls == 0 and len(cache) == T

    def test_resume_after_interruption(self, tmp_path):
        frames = _frames()
        failing = CountingEncoder(fail_after=3)  # 3 batches of 4 frames = 1.5 blocks of 8
        with pytest.raises(KeyboardInterrupt):
            build_feature_cache(frames, failing, tmp_path / "c", batch_size=4, block_size=8, progress=False)
        manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
        assert manifest["frames_done"] == 8 and not manifest["complete"]
        with pytest.raises(CacheMismatchError, match=r"incomplete \(8/37 frames.*resume"):
            FeatureCache.open(tmp_path / "c")
        partial = FeatureCache.open(tmp_path / "c", allow_incomplete=True)
        assert torch.equal(partial.tokens[:8].clone(), _reference(frames, 4)[:8])
        resumed = CountingEncoder()
        cache = build_feature_cache(frames, resumed, tmp_path / "c", batch_size=4, progress=False)
        assert resumed.frames == T - 8, "the resumed build re-encoded finished blocks"
        assert torch.equal(cache.tokens.clone(), _reference(frames, 4))
        # the block hashes of a resumed build equal those of an uninterrupted one
        build_feature_cache(frames, _encoder(), tmp_path / "d", batch_size=4, block_size=8, progress=False)
        assert cache.manifest["source_sha256"] == FeatureCache.open(tmp_path / "d").manifest["source_sha256"]

    @pytest.mark.parametrize(
        "other,field",
        [
            (dict(image_size=64), "image_size"),
            (dict(token_grid=1), "token_grid"),
            (dict(seed=1), "weights_sha256"),
            (dict(embed_dim=8), "embed_dim"),
        ],
    )
    def test_other_encoder_is_refused(self, tmp_path, other, field):
        frames = _frames()
        build_feature_cache(frames, _encoder(), tmp_path / "c", progress=False)
        with pytest.raises(CacheMismatchError, match=f"another encoder.*{field}"):
            FeatureCache.open(tmp_path / "c", encoder=_encoder(**other))
        with pytest.raises(CacheMismatchError, match=f"does not match.*{field}.*overwrite=True"):
            build_feature_cache(frames, _encoder(**other), tmp_path / "c", progress=False)
        rebuilt = build_feature_cache(frames, _encoder(**other), tmp_path / "c", overwrite=True, progress=False)
        assert rebuilt.identity == json.loads(json.dumps(_encoder(**other).identity))

    def test_other_images_or_source_is_refused(self, tmp_path):
        frames = _frames()
        build_feature_cache(frames, _encoder(), tmp_path / "c", progress=False)
        with pytest.raises(CacheMismatchError, match=r"holds tokens of images \[2, 3, 24, 24\]"):
            FeatureCache.open(tmp_path / "c", image_shape=(M, 3, 48, 48))
        changed = frames.clone()
        changed.get(IMAGE_KEY)[0] = 255 - changed.get(IMAGE_KEY)[0]
        with pytest.raises(CacheMismatchError, match="another dataset"):
            FeatureCache.open(tmp_path / "c", source=changed)
        with pytest.raises(CacheMismatchError, match="source_fingerprint"):
            build_feature_cache(changed, _encoder(), tmp_path / "c", progress=False)
        with pytest.raises(CacheMismatchError, match="covers 37 frames"):
            FeatureCache.open(tmp_path / "c", source=_frames(num_frames=30))

    def test_verify_source_checks_every_frame(self, tmp_path):
        frames = _frames()
        cache = build_feature_cache(frames, _encoder(), tmp_path / "c", block_size=8, progress=False)
        cache.verify_source(frames)
        changed = frames.clone()
        changed.get(IMAGE_KEY)[11, 0, 0, 0, 0] ^= 1  # one pixel of a frame the fingerprint skips
        FeatureCache.open(tmp_path / "c", source=changed)  # the cheap fingerprint misses it...
        with pytest.raises(CacheMismatchError, match=r"frames 8\.\.15 of the source differ"):
            cache.verify_source(changed)  # ...the full check does not

    def test_cache_key_separates_encoders(self):
        shape = (M, 3, S, S)
        assert cache_key(_encoder(), shape) == cache_key(_encoder(), shape)
        assert cache_key(_encoder(), shape) != cache_key(_encoder(image_size=64), shape)
        assert cache_key(_encoder(), shape) != cache_key(_encoder(), (1, 3, S, S))

    def test_errors(self, tmp_path):
        with pytest.raises(KeyError, match=r"image key \('observation', 'image'\) not found.*Keys present"):
            build_feature_cache(TensorDict({"x": torch.zeros(3)}, [3]), _encoder(), tmp_path / "a")
        with pytest.raises(FileNotFoundError, match="no feature cache"):
            FeatureCache.open(tmp_path)
        with pytest.raises(FileNotFoundError, match="not a memory-mapped TensorDict"):
            build_feature_cache(tmp_path, _encoder(), tmp_path / "b")
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x.txt").write_text("x")
        with pytest.raises(FileExistsError, match="not empty"):
            build_feature_cache(_frames(), _encoder(), tmp_path / "full", progress=False)
        bad = TensorDict({IMAGE_KEY: torch.zeros(3, 1, S, S, 3, dtype=torch.uint8)}, [3])
        with pytest.raises(ValueError, match="channels-last"):
            build_feature_cache(bad, _encoder(), tmp_path / "c")


class TestFeatureCacheLookups:
    @pytest.fixture
    def cache(self, tmp_path):
        return build_feature_cache(_frames(), _encoder(), tmp_path / "c", progress=False)

    def test_future_index_clamps_to_episode_end(self, cache):
        index = torch.arange(T)
        future = cache.future_index(index, horizon=4)
        episodes = torch.arange(T) // 10
        for t in range(T):  # naive reference
            last = max(i for i in range(T) if episodes[i] == episodes[t])
            assert future[t] == min(t + 4, last)

    def test_cached_visual_tokens_transform(self, cache):
        t = CachedVisualTokens(cache, horizon=5)
        sample = TensorDict({INDEX_KEY: torch.tensor([0, 7, 36])}, batch_size=[3])
        out = t(sample)
        ref = cache.tokens.clone()
        assert torch.equal(out.get(VISUAL_TOKENS_KEY), ref[[0, 7, 36]])
        assert torch.equal(out.get(FUTURE_VISUAL_TOKENS_KEY), ref[[5, 9, 36]])
        with pytest.raises(KeyError, match="frame index key 'index' not found.*Keys present"):
            t(TensorDict({"i": torch.tensor([0])}, batch_size=[1]))

    def test_stage1_reads_only_the_cache(self, cache, tmp_path):
        # a replay buffer of frame indices (no images at all) feeds X_t and X_{t+H}
        rb = ReplayBuffer(
            storage=LazyMemmapStorage(T, scratch_dir=tmp_path / "rb"),
            transform=CachedVisualTokens(cache, horizon=3, index_key="frame"),
            batch_size=6,
        )
        rb.extend(TensorDict({"frame": torch.arange(T)}, batch_size=[T]))
        batch = rb.sample()
        assert IMAGE_KEY not in batch.keys(True, True)
        assert batch.get(FUTURE_VISUAL_TOKENS_KEY).shape == (6, M * 4, 16)
        ref = cache.tokens.clone()
        assert torch.equal(batch.get(VISUAL_TOKENS_KEY), ref[batch["frame"]])


class TestDatasetCoupling:
    """The cache reads edar_rl's dataset format and feeds its ChunkDataset."""

    def test_edar_dataset_directory(self, tmp_path):
        from edar_rl.data.format import DatasetWriter, EdarDataset

        from edar_rl.keys import ACTION_KEY, STATE_KEY

        writer = DatasetWriter(tmp_path / "ds")
        gen = torch.Generator().manual_seed(0)
        for length in (6, 9):
            writer.add_episode(
                TensorDict(
                    {
                        IMAGE_KEY: torch.randint(0, 256, (length, M, 3, S, S), dtype=torch.uint8, generator=gen),
                        ACTION_KEY: torch.randn(length, 4, generator=gen),
                        STATE_KEY: torch.randn(length, 4, generator=gen),
                    },
                    batch_size=[length],
                ),
                task_id=0,
                success=True,
            )
        writer.close(tasks=["reach"], instructions=["reach the goal"], views=["corner", "top"], fps=80)
        dataset = EdarDataset(tmp_path / "ds")
        from_dir = build_feature_cache(tmp_path / "ds", _encoder(), tmp_path / "c1", progress=False)
        from_obj = build_feature_cache(dataset, _encoder(), tmp_path / "c2", progress=False)
        ref = _encoder()(dataset.frames.get(IMAGE_KEY).contiguous())
        assert torch.allclose(from_dir.tokens.clone(), ref, atol=1e-6)
        assert torch.equal(from_dir.tokens.clone(), from_obj.tokens.clone())
        # frame 4 of episode 0 (6 frames) looks 3 ahead: clamped to that episode's last frame 5
        assert from_dir.future_index(torch.tensor([4, 6]), 3).tolist() == [5, 9]


def test_same_weights_from_another_place_match(tmp_path):
    """The weights' hash keys the cache; where they were loaded from only describes it."""
    transformers = pytest.importorskip("transformers")
    config = transformers.DINOv3ViTConfig(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=16
    )
    torch.manual_seed(0)
    model = transformers.DINOv3ViTModel(config)
    for name in ("copy_a", "copy_b"):
        model.save_pretrained(tmp_path / name)
    from edar_rl.vision import make_image_encoder

    enc_a = make_image_encoder("dinov3", pretrained_path=str(tmp_path / "copy_a"), image_size=32)
    enc_b = make_image_encoder("dinov3", pretrained_path=str(tmp_path / "copy_b"), image_size=32)
    assert enc_a.identity["weights"] != enc_b.identity["weights"]
    build_feature_cache(_frames(num_frames=6), enc_a, tmp_path / "c", progress=False)
    FeatureCache.open(tmp_path / "c", encoder=enc_b)  # no error
    assert cache_key(enc_a, (M, 3, S, S)) == cache_key(enc_b, (M, 3, S, S))
    torch.manual_seed(1)
    transformers.DINOv3ViTModel(config).save_pretrained(tmp_path / "other")
    enc_c = make_image_encoder("dinov3", pretrained_path=str(tmp_path / "other"), image_size=32)
    with pytest.raises(CacheMismatchError, match="weights_sha256"):
        FeatureCache.open(tmp_path / "c", encoder=enc_c)


def _build_in_subprocess(frames_dir: str, out_dir: str) -> str:
    # module-level so that a spawned process can unpickle it
    frames = TensorDict.load_memmap(frames_dir)
    # one-frame blocks: a manifest write per frame, so unsynchronised builders would collide
    return str(build_feature_cache(frames, _encoder(), out_dir, batch_size=1, block_size=1, progress=False).path)


def test_concurrent_builders_share_one_cache(tmp_path):
    """Two processes building the same cache at once (the comparison's parallel cells): both get it, intact."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    frames = _frames(num_frames=120)
    frames.memmap_(tmp_path / "frames")
    out = tmp_path / "cache"
    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_build_in_subprocess, str(tmp_path / "frames"), str(out)) for _ in range(2)]
        paths = [f.result(timeout=120) for f in futures]
    assert paths == [str(out)] * 2
    cache = FeatureCache.open(out)
    torch.testing.assert_close(cache.lookup(torch.arange(120)), _reference(frames, batch_size=1))
    assert not list(out.glob(".*.tmp"))  # no temp manifest left behind


@pytest.mark.parametrize("name", ["edar/visual_tokens.memmap", "episode.memmap"])
def test_truncated_cache_is_refused_not_zero_filled(tmp_path, name):
    frames = _frames()
    build_feature_cache(frames, _encoder(), tmp_path / "cache", batch_size=8, progress=False)
    target = tmp_path / "cache" / "tokens" / name
    size = target.stat().st_size
    with open(target, "r+b") as handle:
        handle.truncate(size // 2)
    with pytest.raises(CacheMismatchError, match="truncated or partly copied"):
        FeatureCache.open(tmp_path / "cache")
    with pytest.raises(CacheMismatchError, match="truncated or partly copied"):
        build_feature_cache(frames, _encoder(), tmp_path / "cache", batch_size=8, progress=False)
    assert target.stat().st_size == size // 2  # refused before anything mapped (and grew) the file
