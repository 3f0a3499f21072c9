"""The paper's configs that ship with bench, so that ``bench compare`` runs from any folder.

The repository's ``configs/`` is their one source: a source checkout and an editable
install read them there, and a wheel carries them as ``bench/configs/*.toml``
(``pyproject.toml`` maps the package ``bench.configs`` to the folder ``configs``).
"""

from __future__ import annotations

from pathlib import Path

from bench.errors import ConfigError

#: The folder of bench's package.
PACKAGE = Path(__file__).resolve().parent
#: A config every copy of the paper's configs has (Case B, the flexible joint's bounds).
MARKER = "flexjoint_caseB.toml"


def configs_dir(package: Path = PACKAGE) -> Path:
    """Return the folder of the paper's configs that ship with bench.

    ``package/configs`` in an installed wheel, else the ``configs/`` beside the package
    in a source checkout (or an editable install of one).

    Raises
    ------
    ConfigError
        If neither holds the paper's configs (a broken install): the message says to
        give ``--configs``.
    """
    for d in (package / "configs", package.parent / "configs"):
        if (d / MARKER).is_file():
            return d
    raise ConfigError("--configs", "", "a folder with the paper's configs (none ships with "
                      f"this install of bench, at {package / 'configs'}): give --configs DIR",
                      show_got=False)


def resolve(value: str) -> Path:
    """Return the config file a command line names: a path, or a shipped config's name.

    A bare name such as ``flexjoint_caseB`` (no folder, no ``.toml``) is, in this order,
    the file of that name here, ``<name>.toml`` here (a user's own copy of a shipped
    config wins over it), then the shipped config of that name; anything else is the path
    as given, for :func:`bench.config.load` to read or refuse.
    """
    path = Path(value)
    if ("\0" in value or not value.strip() or path.suffix or len(path.parts) != 1
            or "/" in value or "\\" in value):
        return path
    try:
        if path.exists():
            return path
        local = Path(f"{value}.toml")
        if local.is_file():
            return local
        shipped = configs_dir() / f"{value}.toml"
        return shipped if shipped.is_file() else path
    except (ConfigError, OSError):  # no shipped configs, a name too long for the file system
        return path
