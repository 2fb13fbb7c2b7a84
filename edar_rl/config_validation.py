"""Recipe configs checked before any work starts: keys, ranges, names, worker counts.

Library code (the CLI and the benchmarks compose configs through it), not a recipe: it lives in
``edar_rl`` so nothing outside ``recipes/`` imports from there but the CLI's dispatch to each
recipe's ``main``.

``edar-rl`` composes a command's config through :func:`check_overrides` (every override must
name a key of the config, or a config group option that exists; ``+`` does not make a typo
valid) and then runs :func:`check_config` on the result (numbers in range, names among the
accepted ones, ``num_workers`` capped at the usable cores). Each refusal is a
:class:`~edar_rl.errors.ConfigError` naming the config key and saying what to do, raised
before a dataset is read or an output folder is made.

Free-form keyword nodes (:data:`OPEN_NODES`, e.g. ``context.encoder_kwargs``) accept any child
key, with or without ``+``.
"""

from __future__ import annotations

import difflib
import fnmatch
import logging
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict

from edar_rl.errors import ConfigError

__all__ = ["OPEN_NODES", "check_overrides", "check_config", "context_from_dataset", "usable_cpus", "flat_keys"]

logger = logging.getLogger(__name__)

#: Config nodes whose children are free keyword arguments (an encoder's, a backbone's sizes).
OPEN_NODES: tuple[str, ...] = ("context.encoder_kwargs", "policy.backbone", "policy.instruction")

_MISSING = object()


def usable_cpus() -> int:
    """The CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def flat_keys(cfg: DictConfig) -> list[str]:
    """Every dotted key of ``cfg``: its mapping nodes and their leaves (list items excluded)."""
    out: list[str] = []

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                key = f"{prefix}{k}"
                out.append(key)
                walk(v, key + ".")

    walk(OmegaConf.to_container(cfg, resolve=False), "")
    return out


def _under_open_node(key: str) -> bool:
    return any(key == n or key.startswith(n + ".") for n in OPEN_NODES)


def _unknown_key(key: str, schema: DictConfig, command: str | None) -> ConfigError:
    keys = flat_keys(schema)
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.75)
    parent = key.rpartition(".")[0]
    while parent and OmegaConf.select(schema, parent, default=_MISSING) is _MISSING:
        parent = parent.rpartition(".")[0]
    node = OmegaConf.select(schema, parent) if parent else schema
    siblings = sorted(str(k) for k in node.keys()) if isinstance(node, DictConfig) else []
    where = f"keys under '{parent}'" if parent else "top-level keys"
    guess = f"did you mean {' or '.join(map(repr, close))}? " if close else ""
    show = f" (`edar-rl {command} --cfg` prints the whole config)" if command else ""
    return ConfigError(f"unknown config key '{key}'", hint=f"{guess}The {where}: {', '.join(siblings)}{show}.",
                       key=key)


def _group_options(config_dir: Path, group: str) -> list[str]:
    return sorted(p.stem for p in (config_dir / group).glob("*.yaml"))


def check_overrides(
    config_dir: Path,
    overrides: Sequence[str],
    compose: Callable[[list[str]], DictConfig],
    *,
    command: str | None = None,
) -> list[str]:
    """Refuse overrides that name no key of the config; return them ready for Hydra.

    The schema is the config composed with the group selections among ``overrides`` only
    (``context=images``, ``+paper=metaworld``, ``optim@policy_optim=policy``), so a ``+`` on a
    key the config does not have is refused like a plain typo. Keys under :data:`OPEN_NODES`
    are rewritten to ``++key=value`` (add or set) and ``+key`` on a key that exists to
    ``key``, so both spellings work. Beside ``+paper=...``, a size chosen on the command line
    (``model=cpu_small``) keeps its preset (:func:`_presets_beside_paper`).

    Args:
        config_dir: the recipes' config folder (a sub-folder per config group).
        overrides: the command line's Hydra overrides.
        compose: ``overrides -> config`` (Hydra's compose of the command's config).
        command: the ``edar-rl`` command, named in the messages.

    Returns:
        The overrides to compose with.

    Raises:
        ConfigError: an override does not parse, selects an option that does not exist, or
            names a key that is not in the config (the closest keys are suggested).
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    parser = OverridesParser.create()
    parsed = []
    for line in overrides:
        try:
            parsed.extend(parser.parse_overrides([line]))
        except OverrideParseException as err:
            first = str(err).splitlines()[0]
            raise ConfigError(f"cannot read the override {line!r} ({first})",
                              hint="write key=value, e.g. optim.steps=100 or \"tasks=[reach-v3,push-v3]\"") from err
    groups, keyed = [], []
    for o in parsed:
        group_dir = config_dir / o.key_or_group
        if group_dir.is_dir():
            value = o.value()
            options = _group_options(config_dir, o.key_or_group)
            if isinstance(value, str) and value not in options:
                close = difflib.get_close_matches(value, options, n=1)
                guess = f"did you mean {close[0]!r}? " if close else ""
                raise ConfigError(f"unknown option {o.key_or_group}={value}",
                                  hint=f"{guess}The options of '{o.key_or_group}': {', '.join(options)}.",
                                  key=o.key_or_group)
            groups.append(o.input_line)
        else:
            keyed.append(o)
    schema = compose(groups)
    out = list(groups) + _presets_beside_paper(config_dir, parsed)
    for o in keyed:
        key, line = o.key_or_group, o.input_line
        bare = line.lstrip("+~")
        exists = OmegaConf.select(schema, key, default=_MISSING) is not _MISSING
        if _under_open_node(key) and not o.is_delete():
            parent = key if key in OPEN_NODES else key.rpartition(".")[0]
            if OmegaConf.select(schema, parent, default=_MISSING) is _MISSING:
                raise _unknown_key(key, schema, command)
            out.append("++" + bare)  # add or set: a free keyword may or may not be in the YAML
        elif not exists:
            raise _unknown_key(key, schema, command)
        elif o.is_add() and not o.is_force_add():
            out.append(bare)  # "+key" on a key the config has: Hydra would refuse to append it
        else:
            out.append(line)
    return out


def _presets_beside_paper(config_dir: Path, parsed: Sequence[Any]) -> list[str]:
    """``group.preset=<the option's preset>`` for each ``group=option`` chosen beside ``+paper=...``.

    A paper recipe is a ``_global_`` config merged after the groups: its ``model.preset`` /
    ``policy.preset`` (``paper``) would silently undo ``model=cpu_small``. The size chosen on the
    command line wins; the recipe's other values (``latent_dim``, ``n_exec``...) stay. An explicit
    ``model.preset=...`` is left to decide. A ``context=...`` option wins whole (every key it sets),
    since a recipe's encoder kwargs do not fit another encoder.
    """
    if not any(o.key_or_group == "paper" for o in parsed):
        return []
    named = {o.key_or_group for o in parsed}
    out = []
    for o in parsed:
        value = o.value()
        if o.key_or_group == "paper" or o.package or o.is_delete() or not isinstance(value, str):
            continue
        option = config_dir / o.key_or_group / f"{value}.yaml"
        if not option.is_file():
            continue
        chosen = OmegaConf.load(option)
        if o.key_or_group == "context":
            # a context option is one whole input setting (kind, views, encoder and its kwargs): the recipe's
            # context keys would mix into it (e.g. random-conv with the EfficientNet kwargs), so all of it wins
            for key, val in chosen.items():
                if f"context.{key}" in named:
                    continue
                if OmegaConf.is_dict(val):
                    out += [f"~context.{key}", f"+context.{key}={_hydra_literal(val)}"]
                else:
                    out.append(f"context.{key}={_hydra_literal(val)}")
            continue
        preset = chosen.get("preset")
        if preset is not None and f"{o.key_or_group}.preset" not in named:
            out.append(f"{o.key_or_group}.preset={preset}")
    return out


def _hydra_literal(value: Any) -> str:
    """A YAML value as Hydra override syntax (``{a:1,b:[x,y]}``)."""
    if OmegaConf.is_dict(value) or isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_hydra_literal(v)}" for k, v in value.items()) + "}"
    if OmegaConf.is_list(value) or isinstance(value, (list, tuple)):
        return "[" + ",".join(_hydra_literal(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


# ----------------------------------------------------------------------------- values
@dataclass(frozen=True)
class _Range:
    """A number in ``[low, high]`` (``*_open``: strict bound); ``nullable`` allows ``null``."""

    integer: bool
    low: float | None = None
    low_open: bool = False
    high: float | None = None
    high_open: bool = False
    nullable: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        if self.low is not None and self.high is not None:
            lb, rb = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"{kind} in {lb}{self.low:g}, {self.high:g}{rb}"
        if self.low is not None:
            return f"{kind} {'>' if self.low_open else '>='} {self.low:g}"
        return kind

    def ok(self, value: Any) -> bool:
        if value is None:
            return self.nullable
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.integer and not float(value).is_integer():
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return not (self.high is not None and (value >= self.high if self.high_open else value > self.high))


_POS_INT = _Range(True, 0, low_open=True)
_NONNEG_INT = _Range(True, 0)
_POS = _Range(False, 0, low_open=True)
_NONNEG = _Range(False, 0)
_UNIT = _Range(False, 0, high=1)

#: ``(pattern over dotted keys, range)``; the first matching pattern decides.
RANGES: tuple[tuple[str, _Range], ...] = (
    # first match wins: these exceptions come before the patterns below
    # evaluate benchmark=libero: null is the suite's own limit
    ("libero.max_episode_steps", _Range(True, 0, low_open=True, nullable=True)),
    ("*optim.steps", _POS_INT),
    ("*optim.batch_size", _POS_INT),
    ("*optim.lr", _POS),
    ("*optim.critic_lr", _POS),
    ("*optim.final_lr", _NONNEG),
    ("*optim.weight_decay", _NONNEG),
    ("policy_optim.state_noise", _NONNEG),
    ("data.chunk_size", _POS_INT),
    ("*episodes_per_task", _POS_INT),
    ("*max_episode_steps", _POS_INT),
    ("*num_workers", _NONNEG_INT),
    ("seed", _NONNEG_INT),
    ("*.seed", _NONNEG_INT),
    ("logger.log_every", _POS_INT),
    ("logger.checkpoint_every", _POS_INT),
    ("policy.n_exec", _POS_INT),
    ("policy.num_inference_steps", _POS_INT),
    ("policy.stats_samples", _POS_INT),
    ("policy.instruction.dim", _POS_INT),
    ("model.effect_weight", _NONNEG),
    ("model.num_latent_tokens", _POS_INT),
    ("model.latent_dim", _Range(True, 0, low_open=True, nullable=True)),
    # edar-rl convert: unset (null) keeps the converter's default
    ("image_size", _Range(True, 0, low_open=True, nullable=True)),
    ("max_episodes", _Range(True, 0, low_open=True, nullable=True)),
    ("*image_size", _POS_INT),
    ("demo_ratio", _UNIT),
    ("periodic_eval.every", _NONNEG_INT),
    ("awr.beta", _POS),
    ("awr.max_weight", _POS),
    ("awr.gamma", _Range(False, 0, low_open=True, high=1)),
    ("awr.target_tau", _Range(False, 0, low_open=True, high=1)),
    ("awr.critic_warmup", _NONNEG_INT),
    ("awr.value_hidden", _POS_INT),
)


#: ``command -> (pattern, range)`` rules that come before :data:`RANGES` for that command only.
COMMAND_RANGES: dict[str, tuple[tuple[str, _Range], ...]] = {
    # edar-rl collect: null is the benchmark's horizon (Meta-World's 500, the LIBERO suite's limit)
    "collect": (("max_episode_steps", _Range(True, 0, low_open=True, nullable=True)),),
}


def _choices() -> dict[str, list[str]]:
    # imported here: the model registries pull in torch, which the recipe loads next anyway
    from typing import get_args

    from edar_rl.modules.edar import PRESETS, VARIANTS
    from edar_rl.policies.backbone import PresetName
    from edar_rl.precision import PRECISION_OPTIONS
    from edar_rl.vision.registry import available_encoders

    return {
        "context.kind": ["sim_state", "images"],
        "context.encoder": sorted(available_encoders()),
        "model.preset": sorted(PRESETS),
        "model.variant": sorted(VARIANTS),
        "model.decoder_mask": ["appendix_a", "main_text"],
        "policy.preset": list(get_args(PresetName)),
        "policy.interface": ["latent", "raw_chunk", "action_only_latent"],
        "policy.attention": ["prefix", "full"],
        "policy.conditioning": ["tokens", "adaln"],
        "policy.time_sampling": ["uniform", "beta"],
        "policy.instruction.kind": ["hashed", "minilm", "transformers"],
        "distributed": ["none", "ddp", "fsdp"],
        "method": ["self_imitation", "awr", "latent_sac"],
        "backend": ["process", "ray"],
        "eval.backend": ["process", "ray"],
        "rollouts.exploration": ["random", "deterministic"],
        "render_quality": ["fast", "default"],
        **{k: list(PRECISION_OPTIONS) for k in ("precision", "optim.precision", "policy_optim.precision")},
        **{k: [False, True, "auto"] for k in ("optim.compile", "policy_optim.compile")},
    }


def _leaves(cfg: DictConfig) -> Iterable[tuple[str, Any]]:
    def walk(node: Any, prefix: str):
        if isinstance(node, dict):
            for k, v in node.items():
                yield from walk(v, f"{prefix}{k}.")
        else:
            yield prefix[:-1], node

    yield from walk(OmegaConf.to_container(cfg, resolve=True), "")


def check_config(cfg: DictConfig, *, command: str | None = None) -> DictConfig:
    """Check the values of a composed recipe config; cap worker counts at the usable cores.

    Args:
        cfg: the composed config (changed in place where a worker count is capped).
        command: the ``edar-rl`` command, named in the messages.

    Returns:
        ``cfg``.

    Raises:
        ConfigError: a number outside its range (:data:`RANGES`, after :data:`COMMAND_RANGES` of
            ``command``), a name that is not one of the accepted ones, a ``device`` that is not
            ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, or ``policy.n_exec`` larger than ``data.chunk_size``.
    """
    choices = _choices()
    rules = (*COMMAND_RANGES.get(command or "", ()), *RANGES)
    for key, value in _leaves(cfg):
        if key == "device":
            _check_device(value)
        rule = next((r for pattern, r in rules if fnmatch.fnmatchcase(key, pattern)), None)
        if rule is not None and not rule.ok(value):
            raise ConfigError(f"{key}={value!r} is out of range", hint=f"{key} must be {rule.describe()}", key=key)
        if key in choices and value not in choices[key]:
            close = difflib.get_close_matches(str(value), [str(c) for c in choices[key]], n=1)
            guess = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError(f"{key}={value!r} is not one of {choices[key]}", hint=f"{guess}pass one of them",
                              key=key)
    n_exec, chunk = OmegaConf.select(cfg, "policy.n_exec"), OmegaConf.select(cfg, "data.chunk_size")
    if n_exec is not None and chunk is not None and int(n_exec) > int(chunk):
        raise ConfigError(f"policy.n_exec={n_exec} is larger than data.chunk_size={chunk}",
                          hint="execute at most the predicted chunk: lower policy.n_exec or raise data.chunk_size",
                          key="policy.n_exec")
    attention, conditioning = OmegaConf.select(cfg, "policy.attention"), OmegaConf.select(cfg, "policy.conditioning")
    if conditioning == "adaln" and attention == "full":
        raise ConfigError("policy.conditioning=adaln needs policy.attention=prefix (it modulates the action tokens "
                          "after the condition prefix)", hint="drop policy.attention=full, or also pass "
                          "policy.conditioning=tokens", key="policy.conditioning")
    _cap_workers(cfg)
    return cfg


def _check_device(value: Any) -> None:
    # the spelling only: whether this machine has the device is known when the run resolves it
    from edar_rl.devices import DEVICE_NAMES, check_device_name

    try:
        check_device_name(value)
    except ValueError:
        raise ConfigError(f"device={value!r} is not a device", hint=f"write {DEVICE_NAMES}", key="device") from None


def _cap_workers(cfg: DictConfig) -> None:
    # More worker processes than cores only slow each other down (and each holds its own
    # simulator and model): one per core is the most that helps. A Ray cluster has its own cores.
    cores = usable_cpus()
    for section in ("", "collect.", "eval."):
        key = f"{section}num_workers"
        n = OmegaConf.select(cfg, key)
        on_cluster = (OmegaConf.select(cfg, f"{section}backend") == "ray"
                      and OmegaConf.select(cfg, f"{section}ray_address") is not None)
        if n is None or on_cluster or int(n) <= cores:
            continue
        logger.warning("%s=%d is more than the %d usable CPU core(s): using %d worker process(es) (more "
                       "processes on these cores only slow each other down).", key, int(n), cores, cores)
        with open_dict(cfg):
            OmegaConf.update(cfg, key, cores)


def context_from_dataset(cfg: DictConfig, *, explicit: Iterable[str] = ()) -> DictConfig:
    """Take ``context.camera_names`` / ``context.image_size`` from ``data.dir``'s ``meta.json`` unless set.

    An image context must name the dataset's views, in order, at its image size (what the
    feature cache encodes and the env must render); the config's defaults are Meta-World's
    corner cameras. Options the user did not set (``explicit``) are taken from the dataset, so
    the checkpoint records the right names; ones the user set are checked
    (:func:`edar_rl.context.check_context`). Configs without ``context`` and ``data.dir``, and
    policies that act through an EDAR (whose own context is used), are left alone.

    Args:
        cfg: the composed config (changed in place).
        explicit: the dotted keys the command line set.

    Returns:
        ``cfg``.

    Raises:
        UserError: ``data.dir`` is not a readable dataset, or does not hold the context asked for.
    """
    data_dir = OmegaConf.select(cfg, "data.dir")
    context = OmegaConf.select(cfg, "context")
    interface = OmegaConf.select(cfg, "policy.interface")
    if not data_dir or context is None or interface not in (None, "raw_chunk"):
        return cfg
    from edar_rl.context import ContextSpec, check_context
    from edar_rl.data.format import EdarDataset

    meta = EdarDataset(data_dir).meta  # a missing or damaged dataset is reported here, before any work
    explicit = set(explicit)
    if context.get("kind") == "images":
        taken = {}
        if "context.camera_names" not in explicit and meta.views and list(context.camera_names) != meta.views:
            taken["camera_names"] = list(meta.views)
        size = list(meta.image_size or [])
        if "context.image_size" not in explicit and len(size) == 2 and size[0] == size[1] \
                and int(context.image_size) != size[0]:
            taken["image_size"] = int(size[0])
        if taken:
            logger.info("context from the dataset %s: %s", data_dir, taken)
            with open_dict(cfg):
                for k, v in taken.items():
                    OmegaConf.update(cfg, f"context.{k}", v)
    spec = ContextSpec.from_config(OmegaConf.to_container(cfg.context, resolve=True), data_dir)
    check_context(spec, meta, where=str(data_dir))
    return cfg
