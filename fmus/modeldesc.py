"""The ``modelDescription.xml`` pythonfmu writes, read strictly: the elements and attributes
every bipcons FMU's model description has. A missing one is a :class:`BuildError` naming it
(the FMU being built is not what :mod:`.build` expects), never a ``None`` read further."""

from __future__ import annotations

from xml.etree import ElementTree as ET

from ..errors import BuildError

__all__ = ["attribute", "base_name", "child", "scalar_variables"]


def child(el: ET.Element, tag: str) -> ET.Element:
    """The first ``<tag>`` under ``el``."""
    found = el.find(tag)
    if found is None:
        raise BuildError(f"modelDescription.xml: <{el.tag}> has no <{tag}>")
    return found


def attribute(el: ET.Element, name: str) -> str:
    """The attribute ``name`` of ``el``."""
    value = el.get(name)
    if value is None:
        raise BuildError(f"modelDescription.xml: <{el.tag}> has no {name!r} attribute")
    return value


def scalar_variables(root: ET.Element) -> list[ET.Element]:
    """Every ``ModelVariables/ScalarVariable``, in value-index order (1-based in FMI)."""
    return child(root, "ModelVariables").findall("ScalarVariable")


def base_name(name: str) -> str:
    """``A[1,2]`` -> ``A``: the variable an element of an array belongs to."""
    return name.split("[", 1)[0]
