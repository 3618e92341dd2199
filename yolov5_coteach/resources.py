"""The package's own configs (hyp files, dataset yamls, the demo definition), found by name from any folder.

The top-level ``hyp/`` and ``data/`` folders of the repository are their source; a wheel carries them as
``yolov5_coteach/configs/{hyp,data}`` (``pyproject.toml`` maps the folders). A source checkout or an editable install
reads the top-level folders directly.

Resolution of a ``--data`` / ``--hyp`` argument (``resolve_config``):

1. an existing path → that path: a file in the current folder wins over ours of the same name, as in Ultralytics'
   own ``check_file`` (a user's ``kitti.yaml`` is the one they mean);
2. a bare name that is one of ours (``demo.yaml``, ``kitti.yaml``, ``hyp.coteach.yaml``…) → our file;
3. a bare name Ultralytics ships (``coco8.yaml``…) → passed through to Ultralytics unchanged;
4. anything else → ``FileNotFoundError`` listing what exists.
"""

from __future__ import annotations

from pathlib import Path

KINDS = ("hyp", "data")
_PKG = Path(__file__).resolve().parent


def config_dirs(kind: str) -> list[Path]:
    """Folders holding our ``kind`` configs (``hyp`` or ``data``): the wheel's copy first, then a source checkout's."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return [d for d in (_PKG / "configs" / kind, _PKG.parent / kind) if d.is_dir()]


def available(kind: str) -> list[str]:
    """Names of our ``kind`` configs, e.g. ``['acdc.yaml', 'bdd100k.yaml', 'demo.yaml', ...]``."""
    return sorted({p.name for d in config_dirs(kind) for p in d.glob("*.yaml")})


def find_config(name: str, kind: str) -> Path | None:
    """Our config called ``name`` (with or without ``.yaml``), or None."""
    stem = name if name.endswith((".yaml", ".yml")) else f"{name}.yaml"
    for d in config_dirs(kind):
        if (d / stem).is_file():
            return d / stem
    return None


def _ultralytics_has(name: str, kind: str) -> bool:
    if kind != "data":
        return False
    import ultralytics

    return any((Path(ultralytics.__file__).parent / "cfg").rglob(Path(name).name))


def resolve_config(arg: str | Path, kind: str) -> str:
    """Resolve a ``--data`` or ``--hyp`` argument to a file (or an Ultralytics built-in name).

    Args:
        arg (str | Path): A bare name (``kitti.yaml``), or a path (``data/kitti.yaml``, ``/data/my.yaml``).
        kind (str): ``data`` or ``hyp``.

    Returns:
        (str): The path of the file to read, or ``arg`` unchanged for a dataset name Ultralytics ships.

    Raises:
        FileNotFoundError: Naming the argument and listing our configs of that kind.

    Examples:
        >>> resolve_config("demo.yaml", "data")  # from any folder that holds no demo.yaml of its own
        '/.../yolov5_coteach/configs/data/demo.yaml'
    """
    s = str(arg)
    bare = Path(s).name == s
    if Path(s).expanduser().is_file():
        return str(Path(s).expanduser().resolve())
    if bare and (ours := find_config(s, kind)) is not None:
        return str(ours)
    if bare and _ultralytics_has(s, kind):
        return s
    flag = "--data" if kind == "data" else "--hyp"
    raise FileNotFoundError(
        f"{flag} {s!r}: no such file, and not a config name. Built-in {kind} configs: {', '.join(available(kind))}"
        + (" (and Ultralytics' dataset yamls such as coco8.yaml)" if kind == "data" else "")
    )
