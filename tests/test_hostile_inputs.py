"""Hostile input (issue 7): every bad scenario value, file and option gives its exact one-line
message and exit status 2, never a traceback; extreme but valid values load without a word.

The CLI runs in-process (``bipcons.cli.main`` with ``leave`` made a plain ``sys.exit``), so the
corpus is fast. The corpus of whole files in ``tests/bad_scenarios/`` (36 files) is checked in
``test_scenario.py``; the cases here are further ones.
"""

from __future__ import annotations

import os

import pytest

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
BIG = "1" + "0" * 400        # a 401-digit integer


@pytest.fixture()
def bipcons(cli_inprocess):
    """The CLI in-process (conftest), also refusing any warning on stderr."""
    def run(*argv):
        code, lines = cli_inprocess(*argv)
        assert not any("Warning" in line for line in lines), lines
        return code, lines
    return run


def variant(tmp_path, old: str, new: str):
    """paper.toml with the first ``old`` below the header comment replaced by ``new``."""
    k = PAPER.index('name = "paper"')
    head, body = PAPER[:k], PAPER[k:]
    assert old in body, old
    path = tmp_path / "v.toml"
    path.write_text(head + body.replace(old, new.replace("BIG", BIG), 1))
    return path


# (id, command, text in paper.toml, its replacement, the message after "<file>: ")
SCENARIO_CASES = [
    ('big_int_matrix', 'validate', 'A = [[-1.0, 2.0]',
     'A = [[BIG, 2.0]',
     'agents.A[0][0]: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_c0', 'validate', 'c0 = 1.0 ',
     'c0 = BIG ',
     'gains.c0: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_profile', 'validate', 'omega = 1.0 }, { type = "cosine"',
     'omega = BIG }, { type = "cosine"',
     'leader.phi[0].omega: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_pinning', 'validate', 'pinning = [1.0, 0.0',
     'pinning = [-BIG, 0.0',
     'graph.pinning[0]: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_follower', 'validate', 'follower = 1',
     'follower = BIG',
     'faults[0].follower: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_partition', 'validate', 'partition = [1, 1, -1, -1]',
     'partition = [1, 1, -1, BIG]',
     'graph.partition[3]: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('big_int_tend', 'validate', 't_end = 100.0',
     't_end = BIG',
     'reference.t_end: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('profile_type_list', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = [1] }',
     'faults[0].profile.type: expected a string (one of constant, step, ramp, sinusoid, cosine, exp_approach, piecewise, sum, named), got list [1]'),
    ('profile_type_table', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = { a = 1 } }',
     "faults[0].profile.type: expected a string (one of constant, step, ramp, sinusoid, cosine, exp_approach, piecewise, sum, named), got dict {'a': 1}"),
    ('profile_type_bool', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = true }',
     'faults[0].profile.type: expected a string (one of constant, step, ramp, sinusoid, cosine, exp_approach, piecewise, sum, named), got bool True'),
    ('profile_name_list', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "named", name = [1] }',
     'faults[0].profile.name: expected a string (one of paper_f1, paper_f2, paper_f3, paper_f4), got list [1]'),
    ('profile_name_int', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "named", name = 5 }',
     'faults[0].profile.name: expected a string (one of paper_f1, paper_f2, paper_f3, paper_f4), got int 5'),
    ('profile_terms_string', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "sum", terms = "x" }',
     'faults[0].profile.terms: expected a non-empty list of profiles'),
    ('profile_terms_nested', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "sum", terms = [[1.0]] }',
     "faults[0].profile.terms[0]: expected a number or a table with 'type', got [1.0]"),
    ('profile_pieces_string', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "piecewise", breaks = [1.0], pieces = "ab" }',
     "faults[0].profile.pieces: expected len(breaks) + 1 = 2 profiles, got 'ab'"),
    ('profile_breaks_string', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "piecewise", breaks = "x", pieces = [] }',
     'faults[0].profile.breaks: expected a non-empty list of times'),
    ('profile_breaks_table', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "piecewise", breaks = [{a = 1}], pieces = [1.0, 2.0] }',
     "faults[0].profile.breaks[0]: expected a number, got dict {'a': 1}"),
    ('profile_param_string', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "step", t0 = "1", value = 1.0 }',
     "faults[0].profile.t0: expected a number, got str '1'"),
    ('profile_param_list', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "step", t0 = [1.0], value = 1.0 }',
     'faults[0].profile.t0: expected a number, got list [1.0]'),
    ('profile_param_bigint', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "step", t0 = BIG, value = 1.0 }',
     'faults[0].profile.t0: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('profile_bool', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = true',
     "faults[0].profile: expected a number or a table with 'type', got True"),
    ('profile_string', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = "paper_f1"',
     "faults[0].profile: expected a number or a table with 'type', got 'paper_f1'"),
    ('profile_list', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = [1.0]',
     "faults[0].profile: expected a number or a table with 'type', got [1.0]"),
    ('profile_overflow_ramp', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "ramp", t0 = 0.0, slope = 1e307 }',
     'faults[0].profile: the profile is not finite at t = 18 (value inf); it must stay finite over [0, reference.t_end = 100]'),
    ('profile_overflow_sin', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "sinusoid", amplitude = 1e308, offset = 1e308 }',
     'faults[0].profile: the profile is not finite at t = 0.95 (value inf); it must stay finite over [0, reference.t_end = 100]'),
    ('profile_key_int', 'validate', 'profile = { type = "named", name = "paper_f1" }',
     'profile = { type = "constant", value = 1.0, 3 = 1 }',
     "faults[0].profile.3: unknown key for a 'constant' profile (allowed: type, value)"),
    ('phi_string', 'validate', 'phi = [{ type = "sinusoid", omega = 1.0 }, { type = "cosine", omega = 1.0 }]',
     'phi = "sin"',
     'leader.phi: expected an array, got string "sin"'),
    ('phi_bigint', 'validate', 'phi = [{ type = "sinusoid", omega = 1.0 }, { type = "cosine", omega = 1.0 }]',
     'phi = [BIG, 1.0]',
     'leader.phi[0]: an integer of 401 digits is out of range (at most 2^63 - 1 in magnitude; write a float such as 1e20 for a large number)'),
    ('tend_huge', 'validate', 't_end = 100.0',
     't_end = 1e308',
     'reference.t_end = 1e+308 s with reference.dt = 0.001 s is more than 1e308 steps; at most 1e+09 are allowed: use a larger reference.dt or a shorter horizon'),
    ('dt_denormal', 'validate', 'dt = 1e-3',
     'dt = 1e-320',
     'reference.t_end = 100 s with reference.dt = 9.99989e-321 s is more than 1e308 steps; at most 1e+09 are allowed: use a larger reference.dt or a shorter horizon'),
    ('step_denormal', 'validate', '\nh = 1e-3',
     '\nh = 1e-320',
     'reference.t_end = 100 s with communication.h = 9.99989e-321 s is more than 1e308 steps; at most 1e+09 are allowed: use a larger communication.h or a shorter horizon'),
    ('oi_denormal', 'validate', 'output_interval = 0.01',
     'output_interval = 1e-320',
     'communication.output_interval: 9.99988867183e-321 is not an integer multiple of reference.dt = 0.001 (ratio 9.99988867183e-318)'),
    ('tend_denormal', 'validate', 't_end = 100.0',
     't_end = 5e-324',
     'reference.t_end: 4.94065645841e-324 is not an integer multiple of reference.dt = 0.001 (ratio 4.94065645841e-321)'),
    ('A_huge', 'validate', 'A = [[-1.0, 2.0]',
     'A = [[-1e308, 1e308]',
     'agents: Assumption 1 (rank condition): rank [[A - sI, E], [C, 0]] = 0 < n + q = 3 for every s (the pencil is rank deficient everywhere)'),
    ('weight_huge', 'validate', '[0.0, 2.0, 0.0, 0.0]',
     '[0.0, 1e308, 0.0, 0.0]',
     'gains.varrho: "auto" needs min Re lambda(L_G) > 0, but min Re(lambda(L_G)) = -3.12311 is not positive'),
    ('name_int', 'validate', 'name = "paper"',
     'name = 5',
     'name: expected a string, got 5'),
    ('unspecified_int', 'validate', '"graph.pinning",',
     '5,',
     'unspecified[0]: expected a string, got 5'),
    ('theta0_string', 'validate', 'theta0 = [0.7, 0.0]',
     'theta0 = "x"',
     'leader.theta0: expected a matrix (an array of rows), got string "x"'),
    ('design_W1_neg', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { W1 = -1.0 }',
     'gains.design.W1: must be positive definite, but its smallest eigenvalue is -1'),
    ('design_W1_zero', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { W1 = 0.0 }',
     'gains.design.W1: must be positive definite, but its smallest eigenvalue is 0'),
    ('design_W1_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { W1 = 1e308 }',
     "gains.design: (39) has no certified solution with eps I <= Q <= I for c_n = 1, beta1 = 1, W1 = [[inf]], alpha = None, eps = 0.001: solver status solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_W1_denormal', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { W1 = 1e-320 }',
     "gains.design: (40) corrected has no certified solution with eps I <= Q <= I for rho = 0.1, beta1 = 1, W1 = [[1e-320]], alpha = None, eps = 0.001: solver status solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_W1_matrix_neg', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { W1 = [[-2.0]] }',
     'gains.design.W1: must be positive definite, but its smallest eigenvalue is -2'),
    ('design_gamma_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { gamma = 1e308 }',
     'gains.design: the LMIs cannot be posed with these settings (Problem data contains NaN. Check your parameter values and constants.)'),
    ('design_gamma_denormal', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { gamma = 1e-320 }',
     'gains.design: Theorem 1 (observer LMI) has no certified solution for iota = 6, alpha = None, eps = 0.001; tried (gamma = 9.99989e-321, beta = 1): infeasible'),
    ('design_beta_denormal', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { beta = 1e-320 }',
     "gains.design: Theorem 1 (observer LMI) has no certified solution for iota = 6, alpha = None, eps = 0.001; tried (gamma = 1, beta = 9.99989e-321): solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_alpha_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { alpha = 1e308 }',
     'gains.design: the LMIs cannot be posed with these settings (Problem data contains NaN or Inf. Check your parameter values and constants.)'),
    ('design_alpha_c_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { alpha_c = 1e308 }',
     'gains.design: the LMIs cannot be posed with these settings (Problem data contains NaN or Inf. Check your parameter values and constants.)'),
    ('design_c_n_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { c_n = 1e308 }',
     "gains.design: (39) has no certified solution with eps I <= Q <= I for c_n = 1e+308, beta1 = 1, W1 = [[1.0]], alpha = None, eps = 0.001: solver status solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_beta1_denormal', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { beta1 = 1e-320 }',
     "gains.design: (39) has no certified solution with eps I <= Q <= I for c_n = 1, beta1 = 9.99989e-321, W1 = [[1.0]], alpha = None, eps = 0.001: solver status solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_beta1_huge', 'design', 'iota = 6.0',
     'iota = 6.0\ndesign = { beta1 = 1e308 }',
     "gains.design: (40) corrected has no certified solution with eps I <= Q <= I for rho = 0.1, beta1 = 1e+308, W1 = [[1.0]], alpha = None, eps = 0.001: solver status solver_error: Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True for more information."),
    ('design_rho_huge', 'design', 'rho = 0.1 ',
     'rho = 1e308 ',
     'gains.design: the LMIs cannot be posed with these settings (Numerical result out of range)'),
    ('design_iota_huge', 'design', 'iota = 6.0',
     'iota = 1e308',
     'gains.design: the LMIs cannot be posed with these settings (Numerical result out of range)'),
]


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenario_value(case, tmp_path, bipcons):
    _id, cmd, old, new, message = case
    path = variant(tmp_path, old, new)
    code, lines = bipcons(cmd, path)
    assert (code, lines) == (2, [f"bipcons: error: {path}: {message}"])


# extreme values the schema allows: they load (or design) without an error or a warning
ACCEPTED = [
    ('iota_denormal', 'validate', 'iota = 6.0', 'iota = 1e-320'),
    ('iota_huge', 'validate', 'iota = 6.0', 'iota = 1e308'),
    ('weight_denormal', 'validate', '[0.0, 2.0, 0.0, 0.0]', '[0.0, 1e-320, 0.0, 0.0]'),
    ('pinning_huge', 'validate', 'pinning = [1.0, 0.0', 'pinning = [1e308, 0.0'),
    ('P1_huge', 'validate', 'P1 = [[5.3733, 0.3662], [0.3662, 0.9438]]', 'P1 = [[1e308, 0.0], [0.0, 1e308]]'),
    ('Lbar_huge', 'validate', 'Lbar = [[60.2346, 3.6715]', 'Lbar = [[1e308, 3.6715]'),
    ('design_beta_huge', 'design', 'iota = 6.0', 'iota = 6.0\ndesign = { beta = 1e308 }'),
    ('design_eps_denormal', 'design', 'iota = 6.0', 'iota = 6.0\ndesign = { eps = 1e-320 }'),
    ('design_c_n_denormal', 'design', 'iota = 6.0', 'iota = 6.0\ndesign = { c_n = 1e-320 }'),
    ('design_rho_denormal', 'design', 'rho = 0.1 ', 'rho = 1e-320 '),
]


@pytest.mark.parametrize("case", ACCEPTED, ids=[c[0] for c in ACCEPTED])
def test_extreme_but_valid_value_is_accepted_quietly(case, tmp_path, cli_inprocess):
    _id, cmd, old, new = case
    assert cli_inprocess(cmd, variant(tmp_path, old, new)) == (0, [])


# --------------------------------------------------------------------------- special files
def _special(tmp_path, kind):
    if kind == "fifo":
        path = tmp_path / "scenario.fifo"
        os.mkfifo(path)
        return path
    if kind in ("/dev/zero", "/dev/null"):
        return kind
    path = tmp_path / f"{kind}.toml"
    if kind == "oversized":
        with open(path, "wb") as fh:
            fh.truncate(10 * 2**20 + 1)          # sparse: 10 MiB + 1 byte
    elif kind == "deep_arrays":
        path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    elif kind == "deep_arrays_40":
        path.write_text("x = " + "[" * 40 + "]" * 40 + "\n")
    elif kind == "deep_tables":
        path.write_text("x = " + "{a = " * 300 + "1" + "}" * 300 + "\n")
    elif kind == "deep_profile":
        path = variant(tmp_path, 'profile = { type = "named", name = "paper_f1" }',
                       "profile = " + '{ type = "sum", terms = [' * 20 + "1.0" + "] }" * 20)
    return path


FILE_CASES = [
    ("fifo", "is a FIFO (named pipe), not a scenario file"),
    ("/dev/zero", "is a character device, not a scenario file"),
    ("/dev/null", "is a character device, not a scenario file"),
    ("oversized", "is 10.0 MiB; a scenario file may be at most 10 MiB"),
    ("deep_arrays", "invalid TOML: arrays or tables nested too deeply to parse (at most 32 "
                    "levels are allowed)"),
    ("deep_arrays_40", "x" + "[0]" * 31 + ": arrays and tables nested more than 32 levels deep"),
    ("deep_tables", "x" + ".a" * 31 + ": arrays and tables nested more than 32 levels deep"),
    ("deep_profile", "faults[0].profile" + ".terms[0]" * 14 + ".terms: arrays and tables nested "
                     "more than 32 levels deep"),
]


@pytest.mark.parametrize("kind, message", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_bad_scenario_file(kind, message, tmp_path, bipcons):
    path = _special(tmp_path, kind)
    code, lines = bipcons("validate", path)
    assert (code, lines) == (2, [f"bipcons: error: {path}: {message}"])


# --------------------------------------------------------------------------- options
P = "scenarios/paper.toml"
# (id, arguments after the command; OUT is a fresh folder, the exact last line of stderr)
OPTION_CASES = [
    ("run_step_denormal", ["run", P, "--h", "1e-320"],
     "--h 1e-320: t_end = 100 s with the communication step h = 9.99989e-321 s is more than 1e308 steps; "
     "at most 1e+09 are allowed: use a larger h or a shorter horizon"),
    ("run_tend_huge", ["run", P, "--t-end", "1e308"],
     "--t-end 1e+308: t_end = 1e+308 s with the communication step h = 0.001 s is more than 1e308 steps; at "
     "most 1e+09 are allowed: use a larger h or a shorter horizon"),
    ("run_step_tiny", ["run", P, "--h", "1e-9"],
     "--h 1e-09: t_end = 100 s with the communication step h = 1e-09 s is 1e+11 steps; at most 1e+09 are "
     "allowed: use a larger h or a shorter horizon"),
    ("run_tend_denormal", ["run", P, "--t-end", "1e-320"],
     "--t-end 1e-320: t_end = 9.99989e-321 s is shorter than the time tolerance of the communication grid "
     "(1e-09 h = 1e-12 s)"),
    ("run_memory", ["run", P, "--t-end", "20000", "--output-interval", "0.001"],
     "the recording would need about 32.6 GB of memory (20,000,001 samples x 51 columns, 4 "
     "copies while writing) but about 1 GB is available: lengthen --output-interval (now "
     "0.001 s) or shorten --t-end (now 20000 s)"),
    ("ref_dt_denormal", ["reference", P, "--dt", "1e-320"],
     "--dt 1e-320: t_end = 100 s with the RK4 step dt = 9.99989e-321 s is more than 1e308 steps; at most "
     "1e+09 are allowed: use a larger dt or a shorter horizon"),
    ("ref_tend_huge", ["reference", P, "--t-end", "1e308"],
     "--t-end 1e+308: t_end = 1e+308 s with the RK4 step dt = 0.001 s is more than 1e308 steps; at most 1e+09 "
     "are allowed: use a larger dt or a shorter horizon"),
    ("ref_dt_big", ["reference", P, "--dt", "3e-3"],
     "--dt 0.003: reference dt = 0.003 is too large: fixed-step RK4 needs dt <= 0.002 (the consensus loop "
     "is about 475 rad/s)"),
    ("ref_memory", ["reference", P, "--t-end", "1e6"],
     "the recording would need about 163 GB of memory (100,000,001 samples x 51 columns, 4 "
     "copies while writing) but about 1 GB is available: lengthen "
     "communication.output_interval in the scenario (now 0.01 s) or shorten --t-end (now "
     "1e+06 s)"),
    ("run_step_zero", ["run", P, "--h", "0"],
     "--h: '0' is not a finite number > 0 (see bipcons {cmd} --help)"),
    ("run_step_negative", ["run", P, "--h", "-1e-3"],
     "--h: '-1e-3' is not a finite number > 0 (see bipcons {cmd} --help)"),
    ("run_step_nan", ["run", P, "--h", "nan"],
     "--h: 'nan' is not a finite number > 0 (see bipcons {cmd} --help)"),
    ("run_step_inf", ["run", P, "--h", "inf"],
     "--h: 'inf' is not a finite number > 0 (see bipcons {cmd} --help)"),
    ("run_step_word", ["run", P, "--h", "fast"],
     "--h: 'fast' is not a valid float (see bipcons {cmd} --help)"),
    ("ref_dt_negative", ["reference", P, "--dt", "-1"],
     "--dt: '-1' is not a finite number > 0 (see bipcons {cmd} --help)"),
    ("run_format", ["run", P, "--format", "xls"],
     "--format: 'xls' is not one of 'parquet', 'csv' (see bipcons {cmd} --help)"),
    ("run_scheme", ["run", P, "--scheme", "zigzag"],
     "--scheme: 'zigzag' is not one of 'jacobi', 'gauss-seidel' (see bipcons {cmd} --help)"),
    ("unknown_command", ["frobnicate"], "No such command 'frobnicate' (see bipcons --help)"),
]


@pytest.mark.parametrize("case", OPTION_CASES, ids=[c[0] for c in OPTION_CASES])
def test_bad_option(case, tmp_path, bipcons, monkeypatch):
    from bipcons import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 10**9)
    monkeypatch.chdir(ROOT)
    _id, args, last = case
    if args[0] in ("run", "reference"):
        args = args + ["--out", tmp_path / "out", "--no-plots"]
    code, lines = bipcons(*args)
    # click's usage errors too: one line naming the option (issue 26)
    assert (code, lines) == (2, [f"bipcons: error: {last.format(cmd=args[0])}"])
    assert not (tmp_path / "out").exists()      # refused before anything was written


# --------------------------------------------------------------------------- output folders
def _out_case(tmp_path, kind):
    if kind == "a_file":
        (tmp_path / "afile").write_text("x")
        return tmp_path / "afile" / "sub"
    if kind == "foreign":
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("x")
        return tmp_path / "mine"
    if kind == "many_foreign":
        (tmp_path / "mine").mkdir()
        for k in range(5):
            (tmp_path / "mine" / f"n{k}.txt").write_text("x")
        return tmp_path / "mine"
    if kind == "current":
        (tmp_path / "here").mkdir()
        os.chdir(tmp_path / "here")
        (tmp_path / "here" / "meta.json").write_text("{}")
        return "."
    return "/"


OUT_CASES = [
    ("current", "--out {out}: is the current folder or contains it; bipcons replaces its "
                "output folder as a whole: give a subfolder"),
    ("a_file", "--out {out}: cannot create the folder {parent}: File exists"),
    ("foreign", "--out {out}: holds files bipcons did not write (notes.txt); bipcons replaces "
                "its output folder as a whole: choose a new or empty folder"),
    ("many_foreign", "--out {out}: holds files bipcons did not write (n0.txt, n1.txt, n2.txt "
                     "and 2 more); bipcons replaces its output folder as a whole: choose a new "
                     "or empty folder"),
    ("root", "--out {out}: cannot be the root of the file system"),
]


@pytest.mark.parametrize("command", ["run", "reference"])
@pytest.mark.parametrize("kind, message", OUT_CASES, ids=[c[0] for c in OUT_CASES])
def test_bad_output_folder(kind, message, command, tmp_path, bipcons, monkeypatch):
    monkeypatch.chdir(ROOT)
    out = _out_case(tmp_path, kind)
    code, lines = bipcons(command, ROOT / P, "--out", out)
    parent = tmp_path / "afile"
    assert (code, lines) == (2, [f"bipcons: error: {message.format(out=out, parent=parent)}"])


def test_corpus_size():
    n = (len(SCENARIO_CASES) + len(FILE_CASES) + len(OPTION_CASES) + 2 * len(OUT_CASES))
    assert n >= 60, n
