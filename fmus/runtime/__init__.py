"""The code that runs *inside* the bipcons FMUs (bundled into every FMU's resources).

At build time (:mod:`bipcons.fmus.build`) this folder is copied into the FMU as a package named
``bipcons_fmu_<hash>`` (the hash covers these sources and the bundled ``dynamics.py`` and
``profiles.py``), next to a copy of ``bipcons/dynamics.py`` and ``bipcons/profiles.py``. The
unique, versioned package name means neither an installed ``bipcons`` nor another FMU's copy
of different sources can shadow it: pythonfmu's C++ wrapper puts the FMU's ``resources`` folder
first on ``sys.path`` and imports the slave module named in ``resources/slavemodule.txt``, and
Python caches modules by name, so two FMUs share the package only when its sources are equal.

Modules: :mod:`.base` (the array-backed slave base class), :mod:`.numerics` (expm, probing),
:mod:`.maps` (step maps compiled from the dynamics functions), :mod:`.slaves` (the leader,
plant, follower and do-nothing slaves). Everything here needs Python and numpy only.
"""
