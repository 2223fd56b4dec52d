"""The library versions this package supports (`SUPPORTED`), checked when `lerobot_flowmpc.compat` is
imported: outside a range `UnsupportedVersionError`, a newer patch release of the tested version
`UntestedVersionWarning`; both one line naming the package, the installed and supported versions and the
pin. Versions are read with `importlib.metadata`, so the check imports none of the libraries."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

from packaging.specifiers import SpecifierSet
from packaging.version import InvalidVersion, Version


@dataclass(frozen=True)
class SupportedVersion:
    """A library version range this package was written for, and the version its tests passed with."""

    package: str  # distribution name, as pip spells it
    specifier: str  # supported versions, e.g. ">=0.6.1,<0.7"
    tested: str  # the version the test suite passed with
    required: bool = True  # False: only some features need it (checked when installed)


SUPPORTED: tuple[SupportedVersion, ...] = (
    SupportedVersion("lerobot", ">=0.6.1,<0.7", "0.6.1"),
    SupportedVersion("datasets", ">=4.0,<5", "4.8.5"),
    SupportedVersion("mani-skill", "==3.0.1", "3.0.1", required=False),  # envs, experts, datasets only
)


class UnsupportedVersionError(RuntimeError):
    """An installed library version this package does not support."""


class UntestedVersionWarning(UserWarning):
    """An installed patch release newer than the one this package was tested with."""


def installed_version(package: str) -> str | None:
    """The installed version of a distribution (None when it is not installed)."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def version_problem(supported: SupportedVersion, installed: str | None) -> tuple[bool, str] | None:
    """None when `installed` is supported; else (fatal, one-line message naming the fix).

    Not fatal (a warning) only for a newer patch release of the tested version outside the range, e.g.
    mani-skill 3.0.2 where 3.0.1 is pinned.
    """
    name, spec = supported.package, supported.specifier
    pin = f"pip install '{name}{spec}'"
    if installed is None and not supported.required:
        return None
    if installed is None:
        return True, f"{name} is not installed; lerobot_flowmpc needs {name}{spec}: {pin}"
    try:
        version = Version(installed)
    except InvalidVersion:
        version = None
    if version is not None and SpecifierSet(spec).contains(version, prereleases=True):
        return None
    tested = Version(supported.tested)
    if version is not None and version.release[:2] == tested.release[:2] and version > tested:
        return False, (
            f"{name} {installed} is installed, but lerobot_flowmpc was tested with {name} {supported.tested} "
            f"(supported: {name}{spec}); if something fails, pin the tested release: {pin}"
        )
    return True, (
        f"{name} {installed} is installed, but lerobot_flowmpc supports {name}{spec} (tested with "
        f"{supported.tested}); install a supported version: {pin}"
    )


def check_versions(installed: Callable[[str], str | None] | None = None) -> None:
    """Raise `UnsupportedVersionError` for the first unsupported library of `SUPPORTED`; warn for untested
    patch releases. `installed`: package -> version (default `installed_version`)."""
    installed = installed or installed_version
    for supported in SUPPORTED:
        problem = version_problem(supported, installed(supported.package))
        if problem is None:
            continue
        fatal, message = problem
        if fatal:
            raise UnsupportedVersionError(message)
        warnings.warn(message, UntestedVersionWarning, stacklevel=2)


check_versions()
