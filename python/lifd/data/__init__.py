"""Data: the episode store, HDF5 interop and torch datasets over a store.

:mod:`lifd.data.store` and :mod:`lifd.data.hdf5` are re-exported here; :mod:`lifd.data.dataset`
is imported on its own, which keeps torch out of ``import lifd.data``.
"""

from lifd.data.hdf5 import export_hdf5, import_hdf5
from lifd.data.store import Episode, EpisodeStore, Field, Windows

__all__ = ["Episode", "EpisodeStore", "Field", "Windows", "export_hdf5", "import_hdf5"]
