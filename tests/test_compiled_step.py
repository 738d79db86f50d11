"""The master's compiled step (orchestrator/compiled.py) against the Python step it replaces:
the same FMI calls in the same order, so the same numbers (max difference 0.0), the same
failures (slave, call, status, message) and the same partial results."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

from bipcons import scenario, signals
from bipcons.errors import SimulationError

ROOT = Path(__file__).resolve().parent.parent
run_module = importlib.import_module("bipcons.orchestrator.run")
compiled = importlib.import_module("bipcons.orchestrator.compiled")
_SERIES = [s.name for s in signals.SERIES]


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


@pytest.fixture(scope="module")
def paper():
    return scenario.load(ROOT / "scenarios" / "paper.toml")


def _max_difference(a, b) -> float:
    assert len(a.t) == len(b.t) and np.array_equal(a.t, b.t)
    return max(float(np.max(np.abs(getattr(a, s) - getattr(b, s)))) for s in _SERIES
               if getattr(a, s, None) is not None and np.size(getattr(a, s)))


@pytest.mark.parametrize("settings", [dict(), dict(scheme="gauss-seidel"),
                                      dict(feedthrough=False),
                                      dict(scheme="gauss-seidel", feedthrough=False)])
def test_the_compiled_step_gives_the_same_numbers(paper, fmu_dir, settings, forced_cosim):
    py, used_py = forced_cosim(False, paper, t_end=1.0, fmu_dir=fmu_dir, **settings)
    co, used_co = forced_cosim(True, paper, t_end=1.0, fmu_dir=fmu_dir, **settings)
    assert (used_py, used_co) == (False, True)
    assert _max_difference(py, co) == 0.0


def test_the_default_uses_the_compiled_step_where_it_applies(paper, fmu_dir, forced_cosim):
    _, used = forced_cosim(None, paper, t_end=0.01, fmu_dir=fmu_dir)
    assert used
    delayed = dict(links={"follower1->plant1": {"delay": 2}})
    _, used = forced_cosim(None, paper, t_end=0.01, fmu_dir=fmu_dir, **delayed)
    assert not used          # link effects: the Python step
    with pytest.raises(ValueError, match="compiled step needs FMU slaves without link effects"):
        forced_cosim(True, paper, t_end=0.01, fmu_dir=fmu_dir, **delayed)


@pytest.mark.parametrize("scheme", ["jacobi", "gauss-seidel"])
def test_a_refused_step_fails_the_same_way(paper, fmu_dir, monkeypatch, scheme, forced_cosim):
    """theta0 = 1.7e308 on the leader (the divergence bound out of the way): a follower's gain
    would overflow and it refuses its step with fmi2Discard, in the middle of the master's
    step loop; both steps stop there with the same message and the same samples."""
    real = run_module.network

    def huge(sc):
        net = real(sc)
        net.instances[0].parameters.update({"theta0[1,1]": 1.7e308, "theta0[2,1]": 1.7e308})
        return net
    monkeypatch.setattr(run_module, "network", huge)
    py, _ = forced_cosim(False, paper, t_end=0.2, fmu_dir=fmu_dir, scheme=scheme,
                           output_interval=1e-3, divergence_bound=1e308)
    co, used = forced_cosim(True, paper, t_end=0.2, fmu_dir=fmu_dir, scheme=scheme,
                                output_interval=1e-3, divergence_bound=1e308)
    assert used and isinstance(py, SimulationError) and isinstance(co, SimulationError)
    assert str(co) == str(py)
    assert "(fmi2DoStep) returned fmi2Discard: " in str(co) and "step refused" in str(co)
    assert (co.instance, co.time) == (py.instance, py.time)
    assert co.result.status == py.result.status == "stopped"
    assert len(co.result.t) >= 1
    assert _max_difference(py.result, co.result) == 0.0


def test_the_program_names_every_call_once_per_slave(paper, fmu_dir):
    """The Jacobi program of the paper network: one routing gather, then per feedthrough level
    a gather, each slave's set and feedthrough read, then each slave's step with its output
    read right after it (the calls to one FMU together: issue 25)."""
    from bipcons.orchestrator import algorithm as alg
    from bipcons.orchestrator.execution import Connection, Execution
    from bipcons.orchestrator.manipulators import ProfileSignals
    from bipcons.orchestrator.slave import FMUSlave, LoadedFMU

    net = run_module.network(paper)
    paths = {i.spec: run_module.build_fmu(i.spec, fmu_dir) for i in net.instances}
    loaded = {spec: LoadedFMU(p, fmu_dir / "x" / spec.model_identifier())
              for spec, p in paths.items()}
    slaves = [FMUSlave(i.name, loaded[i.spec], inputs=i.inputs, outputs=i.outputs,
                       parameters=i.parameters) for i in net.instances]
    ex = Execution(slaves, [Connection(a, b) for a, b in net.connections], h=1e-3,
                   algorithm=alg.Jacobi(compiled=False), manipulators=[ProfileSignals(net.signals)])
    try:
        ex.initialize()
        ops, dst, src = compiled.program(ex.algorithm, ex)
        codes = ops[:, 0].tolist()
        n = len(slaves)
        assert codes.count(compiled.STEP) == n
        assert codes.count(compiled.SET) == sum(bool(s.inputs) for s in slaves)
        assert codes.count(compiled.GET_FT) == sum(bool(s.n_feedthrough) for s in slaves)
        assert ops[0].tolist() == [compiled.GATHER, 0, len(ex.route)]
        assert np.array_equal(src[:len(ex.route)], ex.route)
        first_step = codes.index(compiled.STEP)
        tail = [(op, i) for i, s in enumerate(slaves)
                for op in [compiled.STEP] + ([compiled.GET_OUT] if len(s.outputs) > s.n_feedthrough else [])]
        assert [tuple(r) for r in ops[first_step:, :2].tolist()] == tail
        assert compiled.GET_OUT in codes and compiled.SET not in codes[first_step:]
        for i, s in enumerate(slaves):     # a slave's feedthrough read comes right after its set
            rows = [k for k, r in enumerate(ops.tolist()) if r[1] == i and r[0] in (compiled.SET, compiled.GET_FT)]
            if s.inputs and s.n_feedthrough:
                assert [codes[k] for k in rows] == [compiled.SET, compiled.GET_FT] and rows[1] == rows[0] + 1
    finally:
        ex.close()


def test_short_runs_in_a_fresh_process_keep_the_python_step():
    """Importing numba costs more than the compiled step saves on a short run: without numba
    imported, runs below AUTO_MIN_FMU_STEPS keep the Python step (a sweep point's child)."""
    import subprocess
    import sys
    code = ("import sys; from types import SimpleNamespace as S; "
            "from bipcons.orchestrator import algorithm as a; "
            "n = a.AUTO_MIN_FMU_STEPS; ex = lambda k: S(plan=S(k_end=k), slaves=[0] * 9); "
            "print(a._worth_compiling(ex(10)), a._worth_compiling(ex(n // 9 + 1)), "
            "a._worth_compiling(ex(None)), 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "True", "False"]
