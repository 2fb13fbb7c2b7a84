"""The README's "Training from Python" block runs as written, on its synthetic dataset."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_block(section: str) -> str:
    text = README.read_text()
    start = text.index(f"### {section}")
    match = re.compile(r"```python\n(.*?)```", re.S).search(text, start)
    assert match is not None, f"no python block after '### {section}' in {README}"
    return match.group(1)


def test_training_from_python_block_runs(tmp_path, monkeypatch, capsys):
    code = _python_block("Training from Python")
    imports = {m.group(1).split(".")[0] for m in re.finditer(r"^(?:from|import) (\S+)", code, re.M)}
    assert imports == {"edar_rl"}, f"the README block must import edar_rl only, imports {imports}"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 - the README's own code
    agent = namespace["agent"]
    assert agent.edar is not None and agent.n_exec == 4 and agent.policy.interface == "latent"
    assert (tmp_path / "runs/py/edar/edar/model.safetensors").exists()
    assert (tmp_path / "runs/py/policy/agent/edar/config.json").exists()
    step, loss = namespace["read_scalars"]("runs/py/policy")["train/loss"][-1]
    assert step == 20 and f"({step}, {loss})" in capsys.readouterr().out
