"""Typed configs from TOML/dicts (nested dataclasses, unknown keys are errors naming the key and the file), the
one logging setup, and the one CLI every stage's ``main()`` is: ``--config/--set/--out`` plus its input artifacts.
``python -m ferry.config FILE`` prints a config file as the stages read it (its ``extends`` chain resolved).

Ground floor: imports nothing of ours.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import tomllib
import typing
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence, TypeVar

from ferry import deadline
from ferry.io import Busy

T = TypeVar("T")
log = logging.getLogger(__name__)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class ConfigError(ValueError):
    """A config file or override is invalid (names the key, the file and what is allowed)."""


def from_dict(cls: type[T], d: dict[str, Any], where: str = "config", base: Any = None) -> T:
    """Build ``cls`` from a (TOML) dict. Keys not given keep ``base``'s values, else the field's default — for a
    nested table that is the parent's default for it (its ``default_factory``), not the nested class's own."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a table for {cls.__name__}, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} for {cls.__name__}; allowed: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    # A field that belongs to another (``RESET_WITH = {"arch": ("model_kwargs",)}``) falls back to the class's own
    # default when the table changes its owner but does not give it: a default student's fer_vgg widths are not a
    # MobileNet's arguments.
    for owner, dependents in getattr(cls, "RESET_WITH", {}).items():
        if base is not None and owner in d and d[owner] != getattr(base, owner):
            for dep in dependents:
                if dep not in d:
                    f = fields[dep]
                    kwargs[dep] = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            f = fields[k]
            sub_base = getattr(base, k) if base is not None else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            kwargs[k] = from_dict(t, v, f"{where}.{k}", base=sub_base)
        else:
            kwargs[k] = _coerce(t, v, f"{where}.{k}")
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def _coerce(t: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(t)
    args = typing.get_args(t)
    if origin is typing.Union or str(origin) == "types.UnionType":
        if v is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, v, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {v!r} does not fit {t}")
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {v!r}")
        inner = args[0] if args else Any
        return tuple(_coerce(inner, x, where) for x in v)
    if origin is dict or t is dict:
        if not isinstance(v, dict):
            raise ConfigError(f"{where}: expected a table, got {v!r}")
        return dict(v)
    if t is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{where}: expected true/false, got {v!r}")
        return v
    if t is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{where}: expected an integer, got {v!r}")
        return v
    if t is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {v!r}")
        if not math.isfinite(v):  # TOML has inf and nan; no stage setting means either (lr = inf crashed at step 1)
            raise ConfigError(f"{where}: {v!r} is not a finite number")
        return float(v)
    if t is str:
        if not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string, got {v!r}")
        return v
    return v


EXTENDS = "extends"  # a file's top-level key naming the file (relative to it) whose keys it starts from


def read_toml(path: str | Path) -> dict[str, Any]:
    """The TOML file as a dict; a missing, unreadable or invalid file is a one-line ConfigError naming it.

    A file whose top level says ``extends = "other.toml"`` (a path relative to the file) is that file's dict with
    its own keys laid over it, table by table: a key it gives replaces the base's, a table it gives is merged key by
    key, a key it does not give keeps the base's value. A variant recipe is then only what it changes (a name and a
    schedule length), and the resolved dict — what configs, fingerprints and records are built from — is the one
    the whole file would give. Bases may extend others; a cycle is an error naming the chain."""
    return _read_toml(Path(path), ())


def _read_toml(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    d = _read_one_toml(path)
    if EXTENDS not in d:
        return d
    base_name = d.pop(EXTENDS)
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError(f"{path}: {EXTENDS} must be a file name (a string, relative to {path.parent}), "
                          f"got {base_name!r}")
    here = path.resolve()
    base = (path.parent / base_name)
    if base.resolve() in (*chain, here):
        names = " -> ".join(str(p) for p in (*chain, here, base.resolve()))
        raise ConfigError(f"{path}: {EXTENDS} = {base_name!r} makes a cycle ({names}); a base must not extend "
                          "its variants")
    try:
        merged = _read_toml(base, (*chain, here))
    except ConfigError as e:
        raise ConfigError(f"{path}: {EXTENDS} = {base_name!r}: {e}") from None
    return _laid_over(merged, d)


# Keys that own others in any table (a config class's ``RESET_WITH``, e.g. the model table's): a variant that changes
# the owner and does not give its dependents drops the base's, so the class's defaults for the new owner apply — a
# ResNet base's widths and depth are not the arguments of a variant's MobileNet.
RESET_WITH: dict[str, tuple[str, ...]] = {"arch": ("model_kwargs",)}


def _laid_over(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top``'s keys over ``base``'s: tables (inline ones too) merge key by key, anything else (lists included) is
    replaced; a changed owner key (:data:`RESET_WITH`) drops the base's dependents that ``top`` does not give."""
    out = dict(base)
    for owner, dependents in RESET_WITH.items():
        if owner in top and owner in base and top[owner] != base[owner]:
            for dep in dependents:
                if dep not in top:
                    out.pop(dep, None)
    for k, v in top.items():
        out[k] = _laid_over(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_one_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, expected a TOML file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text, expected a TOML file ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None


def extends_chain(path: str | Path) -> list[Path]:
    """The files ``path`` resolves through, itself first, then its base, its base's base…; a bad chain is the
    ConfigError :func:`read_toml` gives."""
    read_toml(path)  # the checks (missing bases, cycles) are read_toml's
    chain, here = [], Path(path)
    while True:
        chain.append(here)
        base = _read_one_toml(here).get(EXTENDS)
        if base is None:
            return chain
        here = here.parent / base


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict's leaves by dotted key (``{"loop": {"lr": 1}}`` -> ``{"loop.lr": 1}``); an empty table is a
    leaf."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def origins(path: str | Path) -> dict[str, tuple[Any, Path]]:
    """Every key of the resolved file (dotted: ``distill.loop.lr``) with its value and the file of the chain that
    gives it: the nearest one, the file itself first (what ``git config --show-origin`` is for git)."""
    chain = extends_chain(path)
    own = [flatten({k: v for k, v in _read_one_toml(f).items() if k != EXTENDS}) for f in chain]
    return {k: (v, next((f for f, d in zip(chain, own) if k in d), chain[-1]))
            for k, v in flatten(read_toml(path)).items()}


def show_main(argv: list[str] | None = None) -> int:
    """``python -m ferry.config FILE``: the file as the stages read it (its ``extends`` chain resolved), a key a
    line, each marked with the base it comes from when not from FILE itself."""
    ap = argparse.ArgumentParser(prog="python -m ferry.config", description=show_main.__doc__.splitlines()[0])
    ap.add_argument("file", help="a TOML config or recipe (e.g. recipes/fer2013_ens_context_long.toml)")
    args = ap.parse_args(argv)
    try:
        got = origins(args.file)
        chain = extends_chain(args.file)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"# {args.file}" + "".join(f" <- {f}" for f in chain[1:]))
    width = max((len(k) for k in got), default=0)
    for k, (v, f) in got.items():
        print(f"{k.ljust(width)} = {json.dumps(v, default=str)}" + ("" if f == chain[0] else f"  # {f}"))
    return 0


def load_toml(cls: type[T], path: str | Path, section: str | None = None) -> T:
    path = Path(path)
    d = read_toml(path)
    if section is not None:
        d = d.get(section, {})
    return from_dict(cls, d, str(path) + (f" [{section}]" if section else ""))


def apply_overrides(d: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``key.sub=value`` overrides (value parsed as TOML, else taken as a string) applied to a nested dict."""
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. loop.epochs=5)")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = d
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p} is not a table")
        node[parts[-1]] = value
    return d


def config_from_args(cls: type[T], path: str | None, overrides: Sequence[str] = ()) -> T:
    """``cls`` from an optional TOML file with ``--set key=value`` overrides on top; errors name the file."""
    d = read_toml(path) if path else {}
    return from_dict(cls, apply_overrides(d, list(overrides)), str(path) if path else "defaults")


# ------------------------------------------------------------------------------------------------ logging + CLI
def setup_logging(level: int = logging.INFO) -> None:
    """Human logs to stderr, one format for every command (a no-op when logging is already configured)."""
    logging.basicConfig(level=level, format=LOG_FORMAT, datefmt="%H:%M:%S", stream=sys.stderr)


class Input(NamedTuple):
    """An input artifact of a stage's CLI: ``--flag PATH`` loaded with the stage's ``load``."""
    flag: str  # "--src"; the stage receives it positionally when required, as keyword ``src`` when optional
    help: str
    required: bool = True

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def stage_main(config_class: type, function: Callable[..., Any], argv: Sequence[str] | None = None, *,
               prog: str, description: str, out: str, inputs: Sequence[Input] = (),
               load: Callable[[str], Any] | None = None, config_help: str = "TOML with the stage's config keys",
               set_example: str = "key=value", summary: Callable[[Any], dict[str, Any] | str] | None = None,
               errors: tuple[type[BaseException], ...] = (), trains: bool = False) -> int:
    """The CLI of a stage ``function(*required_inputs, cfg, out_dir, **optional_inputs) -> result``.

    ``--config FILE`` and ``--set KEY=VALUE`` build ``config_class`` (:func:`config_from_args`); every ``inputs``
    flag is read with ``load`` (e.g. ``Artifact.load``); ``--out`` is the output folder. A bad config or input is
    one logged line and exit 2, before any work; an error of a type in ``errors`` raised by the stage is one logged
    line and exit 1. A stage that ``trains`` takes ``--stop-by WHEN`` (:mod:`ferry.deadline`): a training it stops is
    a warning and exit 75. On success ``summary(result)`` is printed as the last stdout line (JSON for a dict); a
    ``None`` result (a non-zero torchrun rank) prints nothing. Returns the exit status."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    for i in inputs:
        ap.add_argument(i.flag, dest=i.dest, required=i.required, metavar="PATH", help=i.help)
    ap.add_argument("--config", metavar="FILE", help=config_help)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=f"override, e.g. {set_example}")
    ap.add_argument("--out", default=out, metavar="DIR", help=f"output folder (default: {out})")
    if trains:
        ap.add_argument("--stop-by", metavar="WHEN", help="stop training at an epoch boundary so it ends by WHEN "
                        f"({deadline.FORMS}); exit {deadline.EXIT_UNFINISHED}, and the same command continues it")
    args = ap.parse_args(argv)
    setup_logging()
    if inputs and load is None:
        raise TypeError("stage_main: inputs need a load function")
    try:
        cfg = config_from_args(config_class, args.config, args.set)
        if trains:
            deadline.set_env(args.stop_by)  # a bad WHEN (or FERRY_STOP_BY) is bad input: exit 2
        loaded = {i.dest: load(getattr(args, i.dest)) for i in inputs  # type: ignore[misc]
                  if getattr(args, i.dest) is not None}
        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ConfigError(f"--out {args.out} is a file; give a folder (or a path that does not exist)")
    except (ConfigError, ValueError, OSError) as e:
        log.error("%s: %s", prog, e)
        return 2
    positional = [loaded[i.dest] for i in inputs if i.required]
    optional = {i.dest: loaded.get(i.dest) for i in inputs if not i.required}
    try:
        result = function(*positional, cfg, Path(args.out), **optional)
    except (Busy,) + tuple(errors) as e:
        log.error("%s: %s", prog, e)
        return 1
    except deadline.StopBy as e:
        log.warning("%s: %s", prog, e)
        return deadline.EXIT_UNFINISHED
    if result is not None and summary is not None:
        line = summary(result)
        print(line if isinstance(line, str) else json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(show_main())
