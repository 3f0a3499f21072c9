"""Plants and controllers by name: bench's own, or a plugin's, found without editing bench.

A config's ``plant.name`` or ``controller[i].name`` is one of three things:

- a name in bench's registries (:data:`bench.plants.PLANTS`,
  :data:`bench.controllers.CONTROLLERS`): ``flexjoint``, ``mpc_fl``;
- ``"package.module:Name"``: the class ``Name`` of a module importable here (a user's own
  package, installed or on ``PYTHONPATH``);
- the name of an entry point in the group ``bench.plants`` or ``bench.controllers`` of an
  installed distribution (``[project.entry-points."bench.controllers"]`` in its
  ``pyproject.toml``: ``pid = "mypkg.pid:Pid"``).

:func:`find` imports a plugin once and registers it under the name the config gave, so
that the rest of bench (the worker processes included, which get the registrations,
:mod:`bench.experiments.pool`) finds it there like a built-in. :func:`plugins_key` hashes
the sources of the plugins found, for the keys of reused runs.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import re
from importlib import metadata
from pathlib import Path

#: The entry-point group of each kind of component.
GROUPS = {"plant": "bench.plants", "controller": "bench.controllers"}
#: ``package.module:Name`` (``Name`` may be dotted: ``Outer.Inner``).
PLUGIN = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
#: The plugins found in this process: (kind, name) -> class.
_FOUND: dict[tuple[str, str], type] = {}


class PluginError(LookupError):
    """A name that is not bench's and does not load as a plugin; ``args[0]`` says why."""


def registry(kind: str) -> dict:
    """Return bench's registry of ``kind`` (``plant`` or ``controller``)."""
    if kind == "plant":
        from bench.plants import PLANTS

        return PLANTS
    from bench.controllers import CONTROLLERS

    return CONTROLLERS


def find(kind: str, name: str) -> type | None:
    """Return the class named ``name``, registering a plugin's; ``None``: no such name.

    Raises
    ------
    PluginError
        A plugin name (``package.module:Name``, or an entry point's) that does not load:
        the module does not import, has no such attribute, or it is not a class.
    """
    reg = registry(kind)
    if name in reg:
        return reg[name]
    if PLUGIN.match(name):
        module, _, attr = name.partition(":")
        try:
            obj = importlib.import_module(module)
        except Exception as exc:  # noqa: BLE001 - any failure of a user's module, in a line
            raise PluginError(f"module {module!r} does not import ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())})") from None
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise PluginError(f"module {module!r} has no {attr!r}") from None
            obj = getattr(obj, part)
    else:
        points = [ep for ep in metadata.entry_points(group=GROUPS[kind]) if ep.name == name]
        if not points:
            return None
        own = [ep for ep in points if ep.value.startswith("bench.")]
        if own:  # bench's own entry point (maglev) is not taken over by another package's
            points = own
        elif len({ep.value for ep in points}) > 1:
            raise PluginError(f"entry point {name!r} of group {GROUPS[kind]!r} is given by "
                              f"several packages ({', '.join(ep.value for ep in points)}): "
                              "name one as 'package.module:Name'")
        try:
            obj = points[0].load()
        except Exception as exc:  # noqa: BLE001
            raise PluginError(f"entry point {name!r} of group {GROUPS[kind]!r} "
                              f"({points[0].value}) does not load ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())})") from None
    if not inspect.isclass(obj):
        raise PluginError(f"{name!r} is a {type(obj).__name__}, not a class")
    reg[name] = obj
    _FOUND[kind, name] = obj
    return obj


def get(kind: str, name: str) -> type:
    """Return the class named ``name`` (:func:`find`), in any process: a worker's too.

    Raises
    ------
    PluginError
        No such name, or a plugin that does not load.
    """
    cls = find(kind, name)
    if cls is None:
        raise PluginError(f"no {kind} named {name!r}")
    return cls


def adopt(kind: str, name: str, cls: type) -> None:
    """Register ``cls`` as the plugin ``name``, found by another process (a worker's start)."""
    registry(kind)[name] = cls
    _FOUND[kind, name] = cls


def forget() -> None:
    """Unregister every plugin :func:`find` registered in this process (for tests)."""
    for (kind, name) in list(_FOUND):
        registry(kind).pop(name, None)
    _FOUND.clear()


def known(kind: str) -> list[str]:
    """Return the names a config can give for ``kind``: bench's and the entry points'."""
    points = [ep.name for ep in metadata.entry_points(group=GROUPS[kind])]
    return sorted(set(registry(kind)) | set(points))


def default_label(name: str, cls: type) -> str:
    """Return the label of a component named ``name`` when the config gives none.

    The name itself, unless it is a plugin's ``package.module:Name``, which would reach
    file names: then the class's own ``name`` attribute, else its name in lower case.
    """
    if not PLUGIN.match(name):
        return name
    own = getattr(cls, "name", None)
    return own if isinstance(own, str) and re.fullmatch(r"[\w\[\]][\w.\-\[\]]*", own) \
        else cls.__name__.lower()


def plugins_key(names=None) -> str:
    """Return a hash of the source files of the plugins found in this process ('' if none).

    A reused run (``bench compare``'s cache) must not outlive a change to a plugin it ran,
    as it does not outlive a change to bench's own sources. ``names``: only the plugins
    among these ``(kind, name)`` pairs (one run's plant and controller), whatever else this
    process has found.
    """
    for kind, name in names or ():  # found here too: a worker unpickles a class unfound
        find(kind, name)
    found = sorted((k, c) for k, c in _FOUND.items() if names is None or k in names)
    if not found:
        return ""
    h = hashlib.sha256()
    for (kind, name), cls in found:
        h.update(f"{kind}:{name}".encode())
        # the files of the class and of every base it inherits from (a change to a base
        # class's step changes the runs too), bench's own and the standard library's aside
        for base in cls.__mro__:
            if base.__module__.split(".")[0] in ("bench", "builtins", "typing", "abc"):
                continue
            try:
                h.update(Path(inspect.getfile(base)).read_bytes())
            except (OSError, TypeError):  # no file (a notebook's): its qualified name
                h.update(f"{base.__module__}.{base.__qualname__}".encode())
    return h.hexdigest()[:16]


def runs_code_key(names=None) -> str:
    """Return the key of the code that makes a run: bench's and its plugins'.

    Bench's sources (:func:`bench.codekey.code_key`) and the plugins' found here
    (:func:`plugins_key`). A saved run names it; ``bench compare`` reuses a run only when
    it is the current one.
    """
    from bench.codekey import code_key

    plugins = plugins_key(names)
    return code_key() + (f"+{plugins}" if plugins else "")
