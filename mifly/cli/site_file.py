"""Reading a site file for every command that takes one (``mifly site``, ``mifly run --site``, ``mifly anchor plan
--site``): :func:`load_site`. Its own module so that the command modules that read sites do not import each other."""
from __future__ import annotations

__all__ = ["load_site"]


def load_site(path: str, *, check_frequencies: bool = True, max_range_m: float = 5.0, radar=None):
    """The :class:`mifly.core.site.Site` in the file at ``path``, validated (with its frequencies checked against
    the radars' chirp ``radar`` — a ``ChirpConfig``, None: the Position2Go's power-on chirp — up to ``max_range_m``
    unless ``check_frequencies`` is False)."""
    import yaml

    from calibration.file import NumberLoader
    from mifly.core.site import SiteError, check_site_frequencies, site_from_document

    try:
        with open(path, "r", encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise SiteError(f"{path}: cannot read site file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SiteError(f"{path}: not a site file (not UTF-8 text)") from None
    try:
        doc = yaml.load(text, Loader=NumberLoader)  # noqa: S506 - a SafeLoader subclass: 5.0e4 is a number
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise SiteError(f"{path}: not valid YAML{at}") from None
    if doc is None:
        raise SiteError(f"{path}: the file is empty (a site file starts with 'version: 1' and lists 'anchors')")
    site = site_from_document(doc, path)
    if check_frequencies:
        check_site_frequencies(site, radar, max_range_m=max_range_m, where=path)
    return site
