"""Self-contained export of a scenario's co-simulation: an SSP 1.0 archive any SSP master runs.

``export_ssp(scenario, out_dir)`` writes ``out_dir/<name>.ssp``, a zip holding

* ``SystemStructure.ssd``: the components ``leader``, ``plant_<i>``, ``follower_<i>`` and
  ``faults`` (a signal-source FMU that plays the scenario's fault profiles, so the archive runs
  with no script), their connectors, the connections of SPEC section 8, a ``DefaultExperiment``
  with the horizon and the communication step in the ``osp:FixedStepAlgorithm`` annotation
  (``baseStepSize``, what libcosim reads);
* ``resources/<model identifier>.fmu``: the FMUs, one per instance, each built with that
  instance's values as start values (:meth:`bipcons.fmus.build.FMUSpec.with_start`), so a
  master that applies no parameter set (FMPy's ``simulate_ssp``, ecos without
  ``parameter_set``) runs the same system; ``shared_fmus=True``: one per kind and shape, with the
  first instance's values (smaller; then only the parameter sets make the instances);
* ``resources/<component>.ssv``: one parameter set per component with every parameter of that
  instance, computed ones included (``varrho``, ``d``, ``g``, the neighbour weights ``a_nb``),
  bound by the component's ``ParameterBinding`` (bare names: what libcosim, ecos and FMPy read).
  Every set is named after the scenario: ecos applies the sets named in
  ``EcosSimulation.init(parameter_set=<name>)``, libcosim applies every bound set;
* ``OspSystemStructure.xml``: the same system in libcosim's own format.

Signs: the sign of an edge ``a_ij`` is applied inside follower i (``a_nb`` holds the signed
weights), so by default no connection carries a ``LinearTransformation``, and a master that
ignores them (FMPy's ``simulate_ssp``) still sees the right system. ``signed_edges=True`` moves
the sign onto the connections instead (``factor = sgn(a_ij)`` on ``xh_j -> xh_nb``, with
``a_nb = |a_ij|``); libcosim and ecos apply it, FMPy does not.

:func:`read_ssd` reads an exported system back (components, parameters, connections, step),
which is how bipcons' own master runs an ``.ssp`` (:func:`bipcons.toolchains.run_bipcons`).
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING
from xml.etree import ElementTree as ET

import numpy as np

from . import profiles as pf
from .errors import BipconsError
from .renames import keywords

if TYPE_CHECKING:
    from .fmus.build import FMUSpec

__all__ = [
    "SSD_NS",
    "Component",
    "System",
    "component_name",
    "export_ssp",
    "read_ssd",
    "record_columns",
    "system",
    "validate_ssd",
]

SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
OSP_SYS_NS = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"
FAULTS = "faults"


class ExportError(BipconsError):
    """A scenario cannot be exported, or an SSD cannot be read back."""


@dataclass
class Component:
    """One FMU instance of the exported system."""

    name: str
    spec: FMUSpec | Path             # what to build, or the FMU file when read back
    parameters: dict = field(default_factory=dict)   # element name -> float or str
    inputs: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    source: str = ""                 # resources/<file>.fmu


@dataclass
class System:
    name: str
    components: list                 # of Component
    connections: list                # of (source "comp.var", target "comp.var", factor or None)
    h: float                         # the communication step [s]
    t_end: float
    signals: dict = field(default_factory=dict)   # none: every signal comes from an FMU


def component_name(instance: str) -> str:
    """``plant3`` -> ``plant_3``, ``follower3`` -> ``follower_3``, ``leader`` unchanged."""
    for kind in ("plant", "follower"):
        if instance.startswith(kind) and instance[len(kind):].isdigit():
            return f"{kind}_{instance[len(kind):]}"
    return instance


def _ref(ref: str, signals: dict) -> str:
    if ref in signals:
        return f"{FAULTS}.s[{signals[ref] + 1}]"
    inst, _, var = ref.partition(".")
    return f"{component_name(inst)}.{var}"


def record_columns(scenario) -> dict[str, list[str]]:
    """The recorded series (:data:`bipcons.signals.SERIES`) as variables of the exported
    system: {series: [``comp.var``, ...]} in the series' row-major order (the master's
    recording, :func:`bipcons.orchestrator.network.record`, renamed to the SSP components; the
    faults come from the signal-source component)."""
    from . import signals
    from .orchestrator.network import network
    net = network(scenario)
    sig_index = {name: i for i, name in enumerate(net.signals)}

    def ssp(bus: str) -> str:
        if bus in sig_index:
            return f"{FAULTS}.s[{sig_index[bus] + 1}]"
        inst, var = bus.split(".", 1)
        return f"{component_name(inst)}.{var}"
    return {s.name: [ssp(b) for b in net.record[s.name]] for s in signals.SERIES}


@keywords(step="h")
def system(scenario, *, h: float | None = None, signed_edges: bool = False,
           per_instance: bool = False) -> System:
    """The scenario's co-simulation as SSP components and connections (no files written).

    Each component's FMU spec carries start values: with ``per_instance`` that instance's own
    parameters and the values its inputs have at t0 (one FMU per instance: a host that applies
    no parameter set still runs the scenario); otherwise those of the first instance of each
    kind and shape (one FMU per kind and shape, the parameter sets make the instances)."""
    from .fmus.build import FMUSpec
    from .orchestrator.network import network
    from .plan import Plan
    net = network(scenario)
    plan = Plan.grid(scenario.communication.h if h is None else h, scenario.t_end)
    h = plan.h
    sig_index = {name: i for i, name in enumerate(net.signals)}
    comps = []
    firsts: dict[FMUSpec, dict] = {}
    for inst in net.instances:
        params = dict(inst.parameters)
        if inst.spec.kind == "follower":   # every parameter, the defaults the master leaves too
            params.setdefault("u_sampling", "latched")
        comps.append(Component(component_name(inst.name), inst.spec, params,
                               [], list(inst.outputs)))
        firsts.setdefault(inst.spec, params)
    profiles = list(net.signals.values())
    if profiles:
        source = FMUSpec("source", (len(profiles),))
        comps.append(Component(FAULTS, source, {"profiles": pf.dumps(profiles)}, [],
                               [f"s[{i + 1}]" for i in range(len(profiles))]))
        firsts[source] = comps[-1].parameters
    by_name = {c.name: c for c in comps}
    conns: list[list] = []   # [source, target, factor]: _move_signs sets the factor
    for a, b in net.connections:
        src, dst = _ref(a, sig_index), _ref(b, sig_index)
        conns.append([src, dst, None])
        comp, _, var = dst.partition(".")
        by_name[comp].inputs.append(var)
    if signed_edges:
        _move_signs(by_name, conns)
    # start values of each FMU: the first instance's parameters and the values its inputs
    # have at t0 (so the FMU alone, e.g. in fmpy.simulate_fmu, runs that instance with its
    # neighbourhood frozen at t0)
    at_t0 = _initial_values(scenario, profiles)
    inputs_t0: dict[str, dict[str, float]] = {}
    for a, b, factor in conns:
        comp, _, var = b.partition(".")
        inputs_t0.setdefault(comp, {})[var] = at_t0.get(a, 0.0) * (factor or 1.0)
    _, t_end = plan.horizon()
    experiment = (plan.t0, t_end, h)
    new_spec: dict[FMUSpec, FMUSpec] = {}
    for c in comps:
        spec = c.spec
        assert isinstance(spec, FMUSpec)   # every component above is built from its spec
        if per_instance:
            c.spec = spec.with_start({**c.parameters, **inputs_t0.get(c.name, {})}, experiment)
            continue
        if spec not in new_spec:   # the first instance of its kind and shape
            new_spec[spec] = spec.with_start({**firsts[spec], **inputs_t0.get(c.name, {})},
                                             experiment)
        c.spec = new_spec[spec]
    return System(scenario.name, comps, [tuple(c) for c in conns], plan.h, t_end)


def _initial_values(scenario, profiles) -> dict:
    """Outputs at t0 that do not need a run: ``y = C x(0)``, ``x(0)``, ``x0(0)``, ``xh(0)``,
    ``xh0(0)`` and the faults ``f(0)`` (``u(0)`` is computed at initialisation: 0 here)."""
    from .fmus.runtime.base import element_names
    ag, ini = scenario.agents, scenario.initial
    out = {}

    def put(comp, name, value):
        a = np.asarray(value, dtype=float)
        for el, v in zip(element_names(name, a.shape), a.ravel()):
            out[f"{comp}.{el}"] = float(v)
    put("leader", "x0", scenario.leader.x0)
    for i in range(scenario.n_followers):
        put(f"plant_{i + 1}", "x", ini.x[i])
        put(f"plant_{i + 1}", "y", np.asarray(ag.C) @ np.asarray(ini.x[i], dtype=float))
        put(f"follower_{i + 1}", "xh", ini.xh[i])
        put(f"follower_{i + 1}", "xh0", ini.xh0[i])
    if profiles:
        put(FAULTS, "s", pf.evaluate_vector(profiles, np.array([0.0]))[0])
    return out


def _move_signs(by_name: dict, conns: list) -> None:
    """``a_nb[s] = a_ij`` -> ``|a_ij|`` and ``factor = sgn(a_ij)`` on ``xh_j -> xh_nb<s>``."""
    for c in conns:
        comp, _, var = c[1].partition(".")
        # only xh_nb: the distributed leader observer weighs xh0_nb by |a_ij| (SPEC 4)
        if var.startswith("xh_nb"):
            slot = var[len("xh_nb"):].split("[", 1)[0]
            if by_name[comp].parameters[f"a_nb[{slot}]"] < 0:
                c[2] = -1.0
    for comp in by_name.values():
        for k, v in comp.parameters.items():
            if k.startswith("a_nb["):
                comp.parameters[k] = abs(v)


# --------------------------------------------------------------------------- writing
def _num(v: float) -> str:
    return repr(float(v))


def _type_el(parent, ns: str, value, *, with_value: bool):
    tag = "String" if isinstance(value, str) else "Real"
    el = ET.SubElement(parent, f"{{{ns}}}{tag}")
    if with_value:
        el.set("value", value if isinstance(value, str) else _num(value))
    return el


def _ssd(sysm: System, sources: dict) -> bytes:
    ET.register_namespace("ssd", SSD_NS)
    ET.register_namespace("ssc", SSC_NS)
    ET.register_namespace("ssv", SSV_NS)
    ET.register_namespace("osp", OSP_NS)
    d = f"{{{SSD_NS}}}"
    root = ET.Element(f"{d}SystemStructureDescription", version="1.0", name=sysm.name,
                      generationTool="bipcons")
    s = ET.SubElement(root, f"{d}System", name=sysm.name)
    els = ET.SubElement(s, f"{d}Elements")
    for c in sysm.components:
        comp = ET.SubElement(els, f"{d}Component", name=c.name, source=sources[c.name],
                             type="application/x-fmu-sharedlibrary")
        cons = ET.SubElement(comp, f"{d}Connectors")
        for kind, names in (("input", c.inputs), ("output", c.outputs)):
            for v in names:
                _type_el(ET.SubElement(cons, f"{d}Connector", name=v, kind=kind), SSC_NS, 0.0,
                         with_value=False)
        for k, v in c.parameters.items():
            _type_el(ET.SubElement(cons, f"{d}Connector", name=k, kind="parameter"), SSC_NS, v,
                     with_value=False)
        if c.parameters:
            pbs = ET.SubElement(comp, f"{d}ParameterBindings")
            ET.SubElement(pbs, f"{d}ParameterBinding", source=f"resources/{c.name}.ssv")
    cs = ET.SubElement(s, f"{d}Connections")
    for a, b, factor in sysm.connections:
        (ea, _, ca), (eb, _, cb) = a.partition("."), b.partition(".")
        con = ET.SubElement(cs, f"{d}Connection", startElement=ea, startConnector=ca,
                            endElement=eb, endConnector=cb)
        if factor is not None:
            ET.SubElement(con, f"{{{SSC_NS}}}LinearTransformation", factor=_num(factor))
    de = ET.SubElement(root, f"{d}DefaultExperiment", startTime="0.0", stopTime=_num(sysm.t_end))
    ann = ET.SubElement(ET.SubElement(de, f"{d}Annotations"), f"{{{SSC_NS}}}Annotation",
                        type="com.opensimulationplatform")
    alg = ET.SubElement(ann, f"{{{OSP_NS}}}Algorithm")
    ET.SubElement(alg, f"{{{OSP_NS}}}FixedStepAlgorithm", baseStepSize=_num(sysm.h))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _ssv(name: str, parameters: dict) -> bytes:
    v = f"{{{SSV_NS}}}"
    root = ET.Element(f"{v}ParameterSet", version="1.0", name=name)
    ps = ET.SubElement(root, f"{v}Parameters")
    for k, val in parameters.items():
        _type_el(ET.SubElement(ps, f"{v}Parameter", name=k), SSV_NS, val, with_value=True)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _osp(sysm: System, sources: dict) -> bytes:
    ET.register_namespace("", OSP_SYS_NS)
    o = f"{{{OSP_SYS_NS}}}"
    root = ET.Element(f"{o}OspSystemStructure", version="0.1")
    ET.SubElement(root, f"{o}StartTime").text = "0.0"
    ET.SubElement(root, f"{o}BaseStepSize").text = _num(sysm.h)
    ET.SubElement(root, f"{o}Algorithm").text = "fixedStep"
    sims = ET.SubElement(root, f"{o}Simulators")
    for c in sysm.components:
        sim = ET.SubElement(sims, f"{o}Simulator", name=c.name, source=sources[c.name])
        iv = ET.SubElement(sim, f"{o}InitialValues")
        for k, val in c.parameters.items():
            _type_el(ET.SubElement(iv, f"{o}InitialValue", variable=k), OSP_SYS_NS, val,
                     with_value=True)
    cons = ET.SubElement(root, f"{o}Connections")
    for a, b, factor in sysm.connections:
        if factor is not None:   # OSP variable connections carry no transformation
            raise ExportError("OspSystemStructure.xml cannot carry signed connections; "
                              "export without signed_edges")
        vc = ET.SubElement(cons, f"{o}VariableConnection")
        for ref in (a, b):
            comp, _, var = ref.partition(".")
            ET.SubElement(vc, f"{o}Variable", simulator=comp, name=var)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


@keywords(step="h")
def export_ssp(scenario, out_dir, *, h: float | None = None, fmu_dir=None,
               signed_edges: bool = False, shared_fmus: bool = False,
               validate: bool = True, fmi: int = 2) -> Path:
    """Write ``out_dir/<scenario name>.ssp`` (see the module docstring); return its path.

    ``h`` overrides the scenario's communication step; ``fmu_dir`` is the FMU build cache
    (default :func:`bipcons.fmus.build.default_cache_dir`); ``shared_fmus``: one FMU per kind
    and shape instead of one per instance. With ``validate`` the .ssd is checked against the
    SSP 1.0 schema that fmpy ships (needs ``lxml``; skipped without it). The file name is
    :func:`bipcons.outdir.safe_name` of the scenario's (it never leaves ``out_dir``; a name
    holding control characters is refused before any work); the archive is written aside and
    renamed into place, never interrupted by a signal. ``fmi=3``: the FMUs are the FMI 3.0 ones
    (pythonfmu3, the same slaves); the .ssd is the same SSP 1.0 description, its connectors the
    arrays' elements in FMI's structured names (``x[1]``), which SSP 1.0 readers look up as
    scalar variables (docs/toolchains.md says which readers take it).
    """
    from . import interrupt
    from .fmus.build import FMUSpec, build_fmu
    from .outdir import part_file, safe_name
    file_name = safe_name(scenario.name, where=f"{scenario.path or 'scenario'}: name") + ".ssp"
    sysm = system(scenario, h=h, signed_edges=signed_edges, per_instance=not shared_fmus)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    built, sources = {}, {}
    for c in sysm.components:
        if c.spec not in built:
            assert isinstance(c.spec, FMUSpec)      # built from the scenario, never a file here
            built[c.spec] = build_fmu(c.spec.as_fmi(fmi), fmu_dir)
        sources[c.name] = f"resources/{built[c.spec].name}"
    ssd = _ssd(sysm, sources)
    if validate:
        problems = validate_ssd(ssd)
        if problems:
            raise ExportError("the written SystemStructure.ssd fails the SSP 1.0 schema: "
                              + "; ".join(problems[:3]))
    target = out / file_name
    with interrupt.shielded(), part_file(target) as part:
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", ssd)
            for c in sysm.components:
                if c.parameters:
                    # one set name for all: ecos applies the sets named in init(parameter_set=)
                    z.writestr(f"resources/{c.name}.ssv", _ssv(sysm.name, c.parameters))
            for path in sorted(set(built.values())):
                z.write(path, f"resources/{path.name}", compress_type=zipfile.ZIP_STORED)
            if not signed_edges:
                z.writestr("OspSystemStructure.xml", _osp(sysm, sources))
        os.replace(part, target)
    return target


def validate_ssd(data: bytes) -> list[str]:
    """Problems of an .ssd against fmpy's SSP 1.0 XSD (empty: valid). Needs ``lxml``."""
    try:
        from lxml import etree
    except ImportError:  # pragma: no cover - lxml comes with fmpy
        return []
    import fmpy.ssp
    schema_dir = Path(fmpy.ssp.__file__).parent / "schema"
    schema = etree.XMLSchema(etree.parse(str(schema_dir / "SystemStructureDescription.xsd")))
    doc = etree.fromstring(data)
    if schema.validate(doc):
        return []
    return [f"line {e.line}: {e.message}" for e in schema.error_log]


# --------------------------------------------------------------------------- reading back
def read_ssd(folder) -> System:
    """The system of an unzipped .ssp folder: components (``spec`` = the FMU file), their
    parameters (from the bound .ssv files), inputs/outputs (connectors), connections, step."""
    folder = Path(folder)
    ssd_path = folder / "SystemStructure.ssd"
    if not ssd_path.is_file():
        raise ExportError(f"{folder}: no SystemStructure.ssd (unzip the .ssp first)")
    d, c_, v = f"{{{SSD_NS}}}", f"{{{SSC_NS}}}", f"{{{SSV_NS}}}"
    root = ET.parse(ssd_path).getroot()
    comps = []
    for el in root.iter(f"{d}Component"):
        params = {}
        for pb in el.iter(f"{d}ParameterBinding"):
            src = pb.get("source")
            if src is None:
                continue
            for p in ET.parse(folder / src).getroot().iter(f"{v}Parameter"):
                val = next(iter(p))
                value = _attribute(val, "value", folder / src)
                params[p.get("name")] = value if val.tag == f"{v}String" else float(value)
        ins = [x.get("name") for x in el.iter(f"{d}Connector") if x.get("kind") == "input"]
        outs = [x.get("name") for x in el.iter(f"{d}Connector") if x.get("kind") == "output"]
        source = _attribute(el, "source", ssd_path)
        comps.append(Component(_attribute(el, "name", ssd_path), folder / source, params, ins,
                               outs, source))
    conns = []
    for el in root.iter(f"{d}Connection"):
        lt = el.find(f"{c_}LinearTransformation")
        factor = None if lt is None else float(lt.get("factor", "1"))
        if lt is not None and float(lt.get("offset", "0")) != 0.0:
            raise ExportError(f"{ssd_path}: a LinearTransformation with an offset is not supported")
        conns.append((f"{el.get('startElement')}.{el.get('startConnector')}",
                      f"{el.get('endElement')}.{el.get('endConnector')}", factor))
    fsa = root.find(f".//{{{OSP_NS}}}FixedStepAlgorithm")
    if fsa is None:
        raise ExportError(f"{ssd_path}: no osp:FixedStepAlgorithm baseStepSize")
    de = root.find(f"{d}DefaultExperiment")
    stop = None if de is None else de.get("stopTime")
    t_end = float(stop) if stop else float("nan")
    return System(_attribute(root, "name", ssd_path), comps, conns,
                  float(_attribute(fsa, "baseStepSize", ssd_path)), t_end)


def _attribute(el: ET.Element, name: str, path) -> str:
    """An attribute an SSP element must have (:class:`ExportError` naming the file without it)."""
    value = el.get(name)
    if value is None:
        raise ExportError(f"{path}: a {el.tag.rpartition('}')[2]} element has no {name!r} attribute")
    return value


def unzip(ssp, dest) -> Path:
    """Extract an .ssp archive into ``dest`` (libcosim loads a folder, not the zip)."""
    dest = Path(dest)
    with zipfile.ZipFile(ssp) as z:
        z.extractall(dest)
    return dest
