"""The image-feature probe's numerics: ridge path against the closed form, within-task R², token shortcut."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # `benchmarks` lives at the repo root

from benchmarks import probe_image_features as probe  # noqa: E402


def _naive_ridge(x, y, x_test, alpha):
    gram = x.T.double() @ x.double()
    scale = float(torch.linalg.eigvalsh(gram).clamp_min(0).mean()) if x.shape[1] <= x.shape[0] else \
        float(torch.linalg.eigvalsh(x.double() @ x.T.double()).clamp_min(0).mean())
    w = torch.linalg.solve(gram + alpha * scale * torch.eye(x.shape[1], dtype=torch.float64), x.T.double() @ y.double())
    return (x_test.double() @ w).float()


def test_ridge_path_matches_the_closed_form_in_primal_and_dual():
    gen = torch.Generator().manual_seed(0)
    for n, d in ((40, 7), (12, 30)):  # d <= n: covariance; d > n: Gram matrix
        x, x_test = torch.randn(n, d, generator=gen), torch.randn(5, d, generator=gen)
        y = torch.randn(n, 2, generator=gen)
        preds = probe.ridge_path(x, y, x_test, [0.01, 1.0])
        for pred, alpha in zip(preds, [0.01, 1.0]):
            torch.testing.assert_close(pred, _naive_ridge(x, y, x_test, alpha), rtol=1e-4, atol=1e-4)


def test_within_task_r2_ignores_between_task_variance_and_still_targets():
    task = torch.tensor([0] * 4 + [1] * 4)
    y = torch.zeros(8, 9)
    y[:, 0] = torch.tensor([0.0, 0.1, 0.2, 0.3, 5.0, 5.1, 5.2, 5.3])  # object x: moves within both tasks
    perfect = probe._scores(y.clone(), y, task)
    assert perfect["object"]["r2"] == 1.0 and perfect["object"]["tasks"] == 2
    # predicting each task's mean scores 0, although it explains the (large) between-task variance
    means = y.clone()
    for k in (0, 1):
        means[task == k] = y[task == k].mean(0)
    assert abs(probe._scores(means, y, task)["object"]["r2"]) < 1e-6
    # a target that never moves (goal, hand here) is not scored
    assert perfect["goal"]["r2"] is None and perfect["goal"]["tasks"] == 0


def test_one_pass_stage_maps_give_the_encoders_tokens():
    images = torch.randint(0, 256, (3, 2, 3, 128, 128), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    maps = probe._effnet_maps(images, 64, [4, 10], batch=4)
    for stage, grid in ((4, 4), (10, 2)):
        cfg = probe.EncoderConfig("efficientnet_lite0", 128, 64, grid, stage=stage, token_norm="layer")
        torch.testing.assert_close(probe._tokens(maps[stage], cfg, views=2), cfg.build()(images), rtol=1e-4, atol=1e-4)


def test_default_configurations_are_buildable():
    configs = probe.default_configs()
    assert len({c.label for c in configs}) == len(configs)
    for cfg in configs:  # pooling never asks for a grid finer than the stage's feature map
        stride = 8 if cfg.encoder == "offline" else probe.EfficientNetLite0.stage_stride(cfg.stage)
        assert cfg.token_grid is None or cfg.token_grid <= cfg.image_size // stride
