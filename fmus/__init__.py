"""bipcons' FMUs: the slave code bundled into them (:mod:`bipcons.fmus.runtime`) and the build step
(:mod:`bipcons.fmus.build`: generate, bundle, build with pythonfmu, patch the model description,
validate, cache)."""

from .build import BuildError, FMUSpec, build_fmu, default_cache_dir, source_hash

__all__ = ["FMUSpec", "BuildError", "build_fmu", "default_cache_dir", "source_hash"]
