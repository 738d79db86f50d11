"""What makes a bipcons FMU self-describing: units, a DefaultExperiment and
``documentation/index.html`` (the variables and the equations), written by :mod:`.build`.

The equations are SPEC sections 2-5 as the FMUs implement them (the code is
:mod:`bipcons.dynamics`); the page lists every variable of ``modelDescription.xml`` with its
causality, unit, start value and description, so a user of a third-party tool can see what to
set without bipcons.
"""

from __future__ import annotations

import html
from xml.etree import ElementTree as ET

from .modeldesc import attribute, base_name, child, scalar_variables

__all__ = ["EQUATIONS", "HOST_NEEDS", "UNITS", "annotate", "index_html"]

# The paper's states, inputs and outputs are dimensionless; the rates that multiply a state to
# give a time derivative carry 1/s (x' = A x, xh' = ... + Lbar (y - C xh), zh' = -iota E^T E zh).
UNITS = {"A": "1/s", "Lbar": "1/s", "iota": "1/s"}

EQUATIONS = {
    "leader": [
        "x0' = A x0 + B u0,   u0 = theta0^T phi0(t)   (phi0: the regressor profiles)",
        "over a step: exact for u0 linear in t (first-order hold)",
    ],
    "plant": [
        "x' = A x + B u + E f,   y = C x",
        "u, f held over the step (zero-order hold); exact discretisation",
    ],
    "follower": [
        "K = iota E^T,  fh = zh + K xh,  K1 = varrho B^T P1,  Ebar = pinv(B) E",
        "xh'  = A xh + B u + E fh + Lbar (y - C xh)",
        "zh'  = -K E zh - K (A xh + B u + E K xh)",
        "xh0' = A xh0 + B th^T phi0(t) + s rho B B^T P2 eps,   s = +1 ('stable') or -1 ('paper')",
        "th'  = tau1 (phi0 (B^T P2 eps)^T - alpha1 th)",
        "eps  = x0 - xh0 (central)  or  sum_j |a_ij| (xh0_j - xh0) + g (x0 - xh0) (distributed)",
        "phi  = sum_j |a_ij| (xh - sgn(a_ij) xh_j) + g (xh - d xh0)   (xh_j: input xh_nb<j>, a_ij: a_nb[j])",
        "u    = -c K1 phi - Ebar fh + d th^T phi0(t)",
        "c'   = tau2 phi^T P1 B B^T P1 phi   (c_max > 0: c <- min(c, c_max) after each step)",
        ("u(t_k) is sampled from the inputs held at its first read after a step and latched "
         "until the next step; the observer integrates over [t_k, t_k + h] with exactly that u"),
    ],
    "source": [
        "s(t_k) = profiles(t_k) at every communication point (held by whatever it drives)",
    ],
    "consensus": [
        "delta_i = x_i - d_i x0   (SPEC 5: the consensus errors, from the inputs it holds when read)",
    ],
    "null": ["no dynamics (benchmark floor)"],
}


def add_units_and_experiment(root, used, spec) -> None:
    """Into a model description (FMI 2.0 or 3.0): the ``UnitDefinitions`` of the units ``used``
    (after ``CoSimulation``) and the spec's ``DefaultExperiment`` (before ``ModelVariables``),
    each unless already there."""
    if used and root.find("UnitDefinitions") is None:
        ud = ET.Element("UnitDefinitions")
        for unit in sorted(used):
            u = ET.SubElement(ud, "Unit", name=unit)
            ET.SubElement(u, "BaseUnit", s="-1" if unit == "1/s" else "0")
        root.insert(list(root).index(child(root, "CoSimulation")) + 1, ud)
    if spec.experiment and root.find("DefaultExperiment") is None:
        start, stop, step = spec.experiment
        de = ET.Element("DefaultExperiment", startTime=repr(start), stopTime=repr(stop),
                        stepSize=repr(step))
        root.insert(list(root).index(child(root, "ModelVariables")), de)


def annotate(data: bytes, spec, *, loader: bool = False) -> bytes:
    """Add units (with their UnitDefinitions) and the spec's DefaultExperiment; with ``loader``
    the model description says that the binary is the bipcons loader."""
    root = ET.fromstring(data)
    used = set()
    for v in scalar_variables(root):
        unit = UNITS.get(base_name(attribute(v, "name")))
        real = v.find("Real")
        if unit and real is not None:
            real.set("unit", unit)
            used.add(unit)
    add_units_and_experiment(root, used, spec)
    if loader:
        root.set("generationTool", f"{root.get('generationTool', 'PythonFMU')} + the bipcons loader")
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


HOST_NEEDS = {
    True: ("its binary brings up the Python it was built with (or the one named by the "
           "environment variable BIPCONS_FMU_PYTHON) when the host has none, and shares the "
           "host's interpreter when it has one"),
    False: "needs Python 3 with numpy in the host process",
}


def index_html(data: bytes, spec, *, loader: bool = False) -> str:
    """The documentation page: what the FMU computes and every variable."""
    root = ET.fromstring(data)
    ident = attribute(child(root, "CoSimulation"), "modelIdentifier")
    rows = []
    for v in scalar_variables(root):
        typ = next(iter(v))
        start = typ.get("start", "")
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in (
            v.get("name"), v.get("valueReference"), v.get("causality"), typ.tag, typ.get("unit", ""),
            start if len(start) < 60 else start[:57] + "...", v.get("description", ""))) + "</tr>")
    eq = "\n".join(html.escape(line) for line in EQUATIONS.get(spec.kind, []))
    exp = ""
    if spec.experiment:
        exp = (f"<p>Default experiment: start {spec.experiment[0]:g} s, stop "
               f"{spec.experiment[1]:g} s, communication step {spec.experiment[2]:g} s.</p>")
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{html.escape(ident)}</title></head><body>
<h1>{html.escape(ident)}</h1>
<p>{html.escape(root.get("description", ""))}. FMI 2.0 co-simulation, built with pythonfmu by
bipcons ({html.escape(HOST_NEEDS[loader])}). Dimensions: {html.escape(repr(spec.config))}.</p>
<h2>Equations</h2>
<pre>{eq}</pre>
<p>Every input is held over a communication step; outputs are computed at the end of each step
(and <code>u</code> of a follower when it is read, see above). Array variables use FMI's
structured names, row-major and 1-based: <code>A[1,2]</code>, <code>x[1]</code>.</p>
{exp}
<h2>Variables</h2>
<table border="1" cellspacing="0" cellpadding="3">
<tr><th>name</th><th>value reference</th><th>causality</th><th>type</th><th>unit</th><th>start</th><th>description</th></tr>
{chr(10).join(rows)}
</table>
</body></html>
"""
