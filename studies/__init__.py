"""Study runners. The shipped specs (``studies/specs/*.toml``) are data of this package; finding them by
name is the spec loader's job (:func:`unigbp_bench.spec.find_spec`), re-exported here for the studies."""

from unigbp_bench.spec.files import SPEC_DIR, find_spec, looks_like_path, shipped_specs

__all__ = ["SPEC_DIR", "find_spec", "looks_like_path", "shipped_specs"]
