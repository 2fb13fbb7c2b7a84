"""torchrun entry of tests/test_distributed.py: a recipe run that also reports what each rank holds.

``python -m torch.distributed.run --standalone --nproc_per_node=2 tests/_distributed_worker.py <command> <overrides>``
runs ``edar_rl.cli`` unchanged, except that the shared training loop (``edar_rl.trainer.Trainer``) is wrapped to write, per rank,
``<out_dir>/rank<r>.json``: a hash of the trained module's full state (gathered for FSDP, a collective)
and a hash of the first batch the rank sampled (ranks must see different data).
``EDAR_TEST_STOP_AFTER_BATCHES=n`` makes every rank exit when asked for batch ``n`` (a killed job).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _hash(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode())
        h.update(tensors[k].detach().cpu().contiguous().float().numpy().tobytes())
    return h.hexdigest()


def main() -> int:
    import edar_rl.trainer as T
    from edar_rl import keys as K
    from edar_rl.cli import main as cli_main
    from edar_rl.distributed import FullStateModule

    rank = int(os.environ.get("RANK", "0"))

    class ReportingTrainer(T.Trainer):
        def train(self):
            seen: list[str] = []
            stop_after = int(os.environ.get("EDAR_TEST_STOP_AFTER_BATCHES", "0"))
            calls = [0]
            next_batch = self.next_batch

            def first_batch():
                calls[0] += 1
                if stop_after and calls[0] == stop_after:
                    raise SystemExit(f"rank {rank}: stopped at batch {stop_after} (simulated kill)")
                batch = next_batch()
                if not seen:
                    seen.append(_hash({"chunk": batch.get(K.ACTION_CHUNK_KEY)}))
                return batch

            self.next_batch = first_batch
            last = super().train()
            model = self.model
            full = FullStateModule(model).state_dict() if self.distributed.strategy == "fsdp" else model.state_dict()
            from torch.distributed.tensor import DTensor

            report = {
                "params": _hash(full), "first_batch": seen[0] if seen else None, "loss": last.get("train/loss"),
                "sharded": any(isinstance(p, DTensor) for p in model.parameters()),
            }
            (Path(self.out_dir) / f"rank{rank}.json").write_text(json.dumps(report))
            return last

    T.Trainer = ReportingTrainer  # train_edar / train_policy look the loop up when called
    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
