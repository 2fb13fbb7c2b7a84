"""The cameras each simulator renders, and how a dataset's view names map onto them.

An image model sees its views by name: the dataset's ``meta.json`` lists them (``views``), the
checkpoint's :class:`~edar_rl.context.ContextSpec` copies them (``camera_names``), and the
evaluation renders the simulator's cameras of those names. A view that names no camera of the
simulator would fail at the first episode, after training; :func:`check_views` refuses it before
training (:func:`~edar_rl.context.check_context`), before the first episode (``edar-rl
evaluate``) and at conversion (``edar-rl convert``), in one line that names the ``views=``
mapping entry to change.

Datasets name their views after where they come from, so conversion maps them onto the
simulator's cameras (``edar-rl convert ... views={image: agentview, image2: robot0_eye_in_hand}``,
the mapping stored in the converted ``meta.json`` as ``view_mapping``). LeRobot's LIBERO datasets
use :data:`LEROBOT_LIBERO_VIEWS`: the HuggingFace LIBERO dataset the paper trains on names its
views ``observation.images.image`` (agentview) and ``observation.images.image2`` (wrist), as
LeRobot's own LIBERO env does; other ports name the wrist view ``wrist_image``. Those names are
mapped by default when a LeRobot dataset is recognised as LIBERO's (:func:`lerobot_benchmark`),
and are still understood at evaluation (:func:`env_cameras`) for datasets converted before the
mapping existed.

Nothing here imports a simulator: the camera lists are constants, checked against the simulators
by their own tests (``tests/envs/test_libero.py`` reads every camera of a LIBERO scene).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from edar_rl.errors import UserValueError

__all__ = [
    "LIBERO_CAMERAS",
    "CALVIN_CAMERAS",
    "BENCHMARK_CAMERAS",
    "LEROBOT_LIBERO_VIEWS",
    "VIEW_ALIASES",
    "env_cameras",
    "check_views",
    "dataset_benchmark",
    "lerobot_benchmark",
    "split_views",
]

#: The cameras of LIBERO's scenes: the arena's (read from the models of libero_spatial, libero_object,
#: libero_goal and libero_10 task 0; ``paperview`` is in some scenes only) and the Panda's two.
LIBERO_CAMERAS: tuple[str, ...] = (
    "agentview", "robot0_eye_in_hand", "frontview", "birdview", "sideview", "galleryview", "paperview",
    "robot0_robotview",
)
#: CALVIN's RGB cameras (:class:`~edar_rl.envs.libs.calvin.CalvinEnv`'s ``camera_names``).
CALVIN_CAMERAS: tuple[str, ...] = ("static", "gripper")
#: Benchmark -> the cameras its env renders; benchmarks not listed are not checked here (their env checks).
BENCHMARK_CAMERAS: dict[str, tuple[str, ...]] = {"libero": LIBERO_CAMERAS, "calvin": CALVIN_CAMERAS}
_TITLES = {"libero": "LIBERO", "calvin": "CALVIN", "metaworld": "Meta-World"}

#: LeRobot's LIBERO view names (``observation.images.<name>``) -> the LIBERO camera that renders them.
LEROBOT_LIBERO_VIEWS: dict[str, str] = {
    "image": "agentview",
    "image2": "robot0_eye_in_hand",
    "wrist_image": "robot0_eye_in_hand",
}
#: Benchmark -> view names understood as its cameras at evaluation.
VIEW_ALIASES: dict[str, dict[str, str]] = {"libero": LEROBOT_LIBERO_VIEWS}


def env_cameras(benchmark: str, views: Sequence[str]) -> tuple[str, ...]:
    """The cameras that render ``views`` in ``benchmark``'s env (LeRobot's LIBERO names read as LIBERO's cameras)."""
    aliases = VIEW_ALIASES.get(benchmark, {})
    return tuple(aliases.get(v, v) for v in views)


def _suggested_mapping(benchmark: str, sources: Sequence[str]) -> str:
    known, aliases = BENCHMARK_CAMERAS[benchmark], VIEW_ALIASES.get(benchmark, {})
    pairs = [f"{s}: {aliases.get(s, s if s in known else '<camera>')}" for s in sources]
    return "views={" + ", ".join(pairs) + "}"


def check_views(
    benchmark: str | None,
    views: Sequence[str],
    *,
    where: str,
    mapping: Mapping[str, str] | None = None,
) -> tuple[str, ...]:
    """The cameras that render ``views`` in ``benchmark``'s env; a view without one is refused.

    Args:
        benchmark: ``"libero"``, ``"calvin"``; any other (or ``None``) is not checked here.
        views: the view names, in order (a dataset's ``views``, an agent's ``camera_names``).
        where: what holds the views, for the message (``"data/libero"``, ``"the agent runs/policy/agent"``).
        mapping: ``{source view: view}`` the views were converted with (a dataset's ``view_mapping``):
            the message names the entry to change.

    Returns:
        The camera names (:func:`env_cameras`).

    Raises:
        UserValueError: a view names no camera of the benchmark, or two views the same camera.

    Examples:
        >>> check_views("libero", ["image", "image2"], where="the agent")
        ('agentview', 'robot0_eye_in_hand')
    """
    cameras = env_cameras(benchmark or "", views)
    known = BENCHMARK_CAMERAS.get(benchmark or "")
    if known is None:
        return cameras
    source_of = {view: source for source, view in (mapping or {}).items()}
    sources = [source_of.get(v, v) for v in views]
    title = _TITLES.get(benchmark, benchmark)
    for view, camera, source in zip(views, cameras, sources):
        if camera in known:
            continue
        entry = f" (views.{source}={view})" if view in source_of else ""
        raise UserValueError(
            f"view {view!r} of {where}{entry} is not a {title} camera, so no episode could render it",
            hint=f"{title} renders {list(known)}: convert with {_suggested_mapping(benchmark, sources)} "
            "(edar-rl convert), and train on that dataset",
        )
    if len(set(cameras)) != len(cameras):
        twice = sorted({c for c in cameras if cameras.count(c) > 1})
        raise UserValueError(
            f"views {list(views)} of {where} are rendered by the {title} cameras {list(cameras)}: {twice} twice",
            hint="map each view to its own camera when converting: " + _suggested_mapping(benchmark, sources),
        )
    return cameras


def lerobot_benchmark(views: Sequence[str], mapped: Sequence[str] = ()) -> str | None:
    """The benchmark a LeRobot dataset's views belong to, when they tell: ``"libero"`` or ``None``.

    LIBERO when the views are LeRobot's LIBERO views (:data:`LEROBOT_LIBERO_VIEWS`): ``image`` and a
    wrist view (``image2`` or ``wrist_image``), nothing else; or when a view is mapped onto a LIBERO
    robot camera (``agentview``, ``robot0_eye_in_hand``). A lone ``observation.image`` (many LeRobot
    datasets have one) does not tell.

    Args:
        views: the dataset's visual features (``observation.images.image``) or their short names.
        mapped: the names they are converted to.
    """
    prefix = "observation.images."
    names = {v.removeprefix(prefix) for v in views}
    plain = all(v.startswith(prefix) or "." not in v for v in views)
    if plain and "image" in names and names & {"image2", "wrist_image"} and names <= set(LEROBOT_LIBERO_VIEWS):
        return "libero"
    if {"agentview", "robot0_eye_in_hand"} & set(mapped):
        return "libero"
    return None


def dataset_benchmark(meta: Any) -> str | None:
    """The simulator whose cameras a dataset's views are (``meta.json``'s ``benchmark``, else told by its source).

    Args:
        meta: a :class:`~edar_rl.data.format.DatasetMeta`.
    """
    benchmark = getattr(meta, "benchmark", None)
    if benchmark:
        return str(benchmark)
    source = str(getattr(meta, "source", ""))
    if source in ("libero", "calvin", "metaworld"):
        return source
    if source.startswith("lerobot"):
        return lerobot_benchmark(list(getattr(meta, "view_mapping", {}) or meta.views), meta.views)
    return None


def split_views(
    views: Mapping[str, str] | Sequence[str], default_name: Any = None
) -> tuple[list[str], list[str]]:
    """``(sources, names)`` of a reader's ``views`` option: a ``{source: name}`` mapping, or sources named by default.

    Args:
        views: ``{source view: view name}`` (read those, in order, under those names) or a
            sequence of source views (named ``default_name(source)``).
        default_name: ``source -> name`` for a sequence (default: the source's own name).

    Examples:
        >>> split_views({"image": "agentview", "image2": "robot0_eye_in_hand"})
        (['image', 'image2'], ['agentview', 'robot0_eye_in_hand'])
        >>> split_views(["rgb_static"], lambda s: s.removeprefix("rgb_"))
        (['rgb_static'], ['static'])
    """
    if isinstance(views, Mapping):
        sources, names = [str(k) for k in views], [str(v) for v in views.values()]
    else:
        sources = [str(v) for v in views]
        names = [str(default_name(s)) if default_name is not None else s for s in sources]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise UserValueError(f"views={dict(zip(sources, names))} names two views {twice}",
                             hint="give every view a name of its own")
    return sources, names
