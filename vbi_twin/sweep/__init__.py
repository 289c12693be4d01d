"""Sweeps of many crossings: grids (speed × road class × seed × vehicle), backends (local processes,
Dask), a resumable table store, DAF statistics and plots. The ``vbi-twin sweep`` command is in
:mod:`vbi_twin.cli.sweep`.

The package-level names are imported from their submodule on first use, so that registering the
command (``vbi_twin.cli.sweep``) does not load multiprocessing, the store or numpy's statistics.
"""

from vbi_twin.lazy_names import lazy_package

_SUBMODULE_NAMES = {   # the package-level names by submodule, imported on first use (PEP 562)
    'backends': ('Backend', 'backend_from_options'),
    'grid': ('SweepGrid', 'SweepRow', 'derive_profile_seed', 'expand'),
    'runner': ('SweepOutcome', 'plan_chunks', 'run_sweep', 'sweep_fingerprint'),
    'stats': ('AASHTO_IM', 'DEFAULT_CODE_DAF', 'DafStatistics', 'daf_statistics', 'grouped_statistics'),
    'store': ('COLUMNS', 'StoreError', 'TableStore', 'read_table', 'write_table'),
}
__all__, __getattr__, __dir__ = lazy_package(__name__, _SUBMODULE_NAMES)
