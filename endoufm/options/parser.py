"""Parsing: defaults, then ``--config FILE`` (YAML; may be repeated, later files win), then the command line.

``build_parser(groups)`` gives every command the same help layout (``HelpFormatter``) and one boolean style
(``unify_booleans``); ``parse_options`` resolves and checks the values (``checks.check_options``);
``options_from_dict`` rebuilds a namespace from stored values.
"""

from __future__ import annotations

import argparse
import os
import re
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence

import yaml

from .checks import OptionsError, check_options
from .groups import GROUPS, TRAIN_GROUPS, checkpoint_path, parse_bool

__all__ = ["HelpFormatter", "BOOL_METAVAR", "unify_booleans", "new_parser", "build_parser", "load_config_file",
           "parse_options", "options_from_dict", "list_options", "known_actions", "resolve_config_path",
           "CONFIG_PATH_SUFFIX"]


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """``--help`` of every EndoUFM command: the description as written (usage examples one per line) and
    ``(default: X)`` after an option's help, except where the help already states its default, the option is
    required, or there is no default (``None``). Booleans and lists print as they are typed
    (``true``/``false``, ``0 -1 1``)."""

    def _format_usage(self, usage, actions, groups, prefix) -> str:
        # the required options and positionals only, then "[options]": the groups below list the others
        if usage is not None:
            return super()._format_usage(usage, actions, groups, prefix)
        shown = [a for a in actions if a.required or not a.option_strings]
        text = super()._format_usage(None, shown, [], prefix).rstrip("\n")
        return text + " [options]\n\n"

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (action.required or default is None or default is argparse.SUPPRESS or not action.option_strings
                or _STATES_DEFAULT.search(text)):
            return text
        if isinstance(default, bool):
            shown = "true" if default else "false"
        elif isinstance(default, (list, tuple)):
            if not default:
                return text
            shown = " ".join(str(v) for v in default)
        else:
            shown = str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


BOOL_METAVAR = "true|false"
# a help text that already says what the default is ("default: ...", "(default per dataset ...", "%(default)s")
_STATES_DEFAULT = re.compile(r"default\s*[:=]|\(default|%\(default\)|default per|default \(", re.IGNORECASE)


def unify_booleans(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """One boolean style everywhere: every ``type=parse_bool`` option and every ``store_true`` flag accepts both
    ``--x`` (= true) and ``--x true|false`` (also yes/no, 1/0, on/off), so a config's ``x: true`` and a bare
    flag both work. Applied by ``build_parser`` to every group and script option; scripts with a plain
    argparse parser call it themselves. Returns ``parser``."""
    for action in parser._actions:
        if isinstance(action, argparse._StoreTrueAction):
            # a store_true flag becomes the same optional-value boolean (its default stays False)
            action.__class__ = argparse._StoreAction
            action.type = parse_bool
        if action.type is parse_bool and action.option_strings:
            action.nargs = "?"
            action.const = True
            action.metavar = BOOL_METAVAR
    return parser


def new_parser(description: Optional[str] = None) -> argparse.ArgumentParser:
    """An empty parser with EndoUFM's help layout (``HelpFormatter``); call ``unify_booleans`` after adding
    the options (``build_parser`` does both)."""
    return argparse.ArgumentParser(description=description, formatter_class=HelpFormatter)


def build_parser(groups: Iterable[str] = TRAIN_GROUPS, description: Optional[str] = None,
                 extra: Optional[Callable[[argparse.ArgumentParser], None]] = None) -> argparse.ArgumentParser:
    """An argparse parser holding the named option groups (and ``extra`` options of one script)."""
    p = new_parser(description)
    groups = list(groups)
    if "general" not in groups:
        groups.insert(0, "general")
    for name in groups:
        GROUPS[name](p)
    if extra is not None:
        extra(p)
    return unify_booleans(p)


def known_actions(parser: argparse.ArgumentParser) -> Dict[str, argparse.Action]:
    """The options of ``parser`` by destination name (``--help`` left out)."""
    return {a.dest: a for a in parser._actions if a.dest not in ("help",)}


def _convert(action: argparse.Action, value: Any, where: str) -> Any:
    """Convert a YAML value with the option's own type and check its choices."""
    if value is None:
        return None

    def one(v: Any) -> Any:
        if action.type in (int, float) and isinstance(v, bool):
            raise OptionsError(f"{where}: expected a number, got {v!r}")
        if action.type is int and isinstance(v, float) and not v.is_integer():
            raise OptionsError(f"{where}: expected an integer, got {v!r}")
        if action.type is not None and not (isinstance(v, bool) and action.type is not parse_bool):
            try:
                v = action.type(v)
            except (TypeError, ValueError, argparse.ArgumentTypeError) as exc:
                raise OptionsError(f"{where}: {exc}") from None
        if action.choices is not None and v not in action.choices:
            raise OptionsError(f"{where}: {v!r} is not one of {list(action.choices)}")
        return v

    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        if not isinstance(value, bool):
            raise OptionsError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(action, argparse._AppendAction):
        return [one(v) for v in (value if isinstance(value, (list, tuple)) else [value])]
    if action.nargs in ("+", "*") or isinstance(action.nargs, int) and action.nargs > 1:
        if not isinstance(value, (list, tuple)):
            value = [value]
        if action.nargs == "+" and len(value) == 0:
            raise OptionsError(f"{where}: expected at least one value")
        if isinstance(action.nargs, int) and len(value) != action.nargs:
            raise OptionsError(f"{where}: expected {action.nargs} values, got {len(value)}")
        return [one(v) for v in value]
    if isinstance(value, (list, dict)):
        raise OptionsError(f"{where}: expected a single value, got {value!r}")
    return one(value)


CONFIG_PATH_SUFFIX = "_ckpt"
"""Options whose names end so are file paths: a config file's relative value is resolved by
:func:`resolve_config_path`."""


def resolve_config_path(config_path: str, value: str) -> str:
    """A relative checkpoint path written in a config file, looked up in the config's folder and then in each
    folder above it (so ``configs/x.yaml`` can name ``pretrained/y.pth`` relative to the repository root, from
    any working directory); the first folder that holds it wins. Absolute paths, and relative ones found
    nowhere, are returned unchanged (the loader then names the missing file), and so is a value that names no file
    (``none``, :func:`~endoufm.options.groups.checkpoint_path`): it is never looked up as a path."""
    if checkpoint_path(value) is None or os.path.isabs(value):
        return value
    folder = os.path.dirname(os.path.abspath(config_path))
    while True:
        candidate = os.path.join(folder, value)
        if os.path.exists(candidate):
            return os.path.normpath(candidate)
        parent = os.path.dirname(folder)
        if parent == folder:
            return value
        folder = parent


def load_config_file(path: str, parser: argparse.ArgumentParser) -> Dict[str, Any]:
    """Read a YAML config and check every key against ``parser``'s options.

    Relative ``*_ckpt`` paths are resolved by :func:`resolve_config_path`.
    Raises ``OptionsError`` naming the file and the key for an unknown key or a bad value. A config may
    hold options of groups the parser does not have (a training config read by an evaluation script):
    those are returned under the key ``"__other__"`` and not applied.
    """
    if not os.path.isfile(path):
        raise OptionsError(f"config file not found: {path}")
    with open(path, "r") as f:
        try:
            data = yaml.safe_load(f) or {}
        except yaml.YAMLError as exc:
            raise OptionsError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise OptionsError(f"{path}: expected a mapping of option names to values, got {type(data).__name__}")
    known = known_actions(parser)
    all_known = known_actions(build_parser(GROUPS.keys()))
    out: Dict[str, Any] = {}
    other: Dict[str, Any] = {}
    for key, value in data.items():
        key = str(key).lstrip("-").replace("-", "_")
        if key == "config":
            raise OptionsError(f"{path}: a config file cannot name another config (key 'config')")
        if key.endswith(CONFIG_PATH_SUFFIX) and isinstance(value, str):
            value = resolve_config_path(path, value)
        if key in known:
            out[key] = _convert(known[key], value, f"{path}: option '{key}'")
        elif key in all_known:
            other[key] = _convert(all_known[key], value, f"{path}: option '{key}'")
        else:
            raise OptionsError(f"{path}: unknown option '{key}' (see --help for the option names)")
    out["__other__"] = other
    return out


def parse_options(argv: Optional[Sequence[str]] = None, groups: Iterable[str] = TRAIN_GROUPS,
                  description: Optional[str] = None,
                  extra: Optional[Callable[[argparse.ArgumentParser], None]] = None) -> argparse.Namespace:
    """Defaults, then ``--config FILE``, then the command line."""
    parser = build_parser(groups, description, extra)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=str, action="append", default=None)
    known, _ = pre.parse_known_args(argv)
    for path in known.config or []:
        values = load_config_file(path, parser)
        values.pop("__other__")
        parser.set_defaults(**values)
    opts = parser.parse_args(argv)
    check_options(opts)
    return opts


def options_from_dict(values: Dict[str, Any], groups: Iterable[str] = GROUPS.keys(),
                      strict: bool = True) -> argparse.Namespace:
    """Defaults of ``groups`` updated with ``values`` (for tests and for stored run options).

    With ``strict`` an unknown key raises ``OptionsError``.
    """
    parser = build_parser(groups)
    opts = parser.parse_args([])
    known = known_actions(parser)
    for key, value in values.items():
        if key not in known:
            if strict:
                raise OptionsError(f"unknown option '{key}'")
            continue
        setattr(opts, key, _convert(known[key], value, f"option '{key}'"))
    return opts


def list_options(groups: Iterable[str] = GROUPS.keys()) -> List[str]:
    return sorted(known_actions(build_parser(groups)).keys())
