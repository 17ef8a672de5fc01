"""Batch morphs of whole datasets on Dask distributed: ``facecloud batch MANIFEST --out DIR``.

* :func:`run` — every job of a manifest on a Dask cluster (a ``LocalCluster``
  for the run, a running scheduler, or a given client); resumable; writes
  ``DIR/<name>/`` per job and ``DIR/report.json``.
* :func:`load_manifest` — read and check a manifest (TOML or JSON), every
  problem at once (:class:`ManifestError`); :func:`schema` its JSON Schema.
* :func:`facecloud.batch.job.run_job` — one job, as a worker runs it.

Dask is an optional dependency (``pip install 'facecloud[batch]'``); it is
imported only when :func:`run` runs. The manifest format is described in
:mod:`facecloud.batch.manifest`, the job's folder in :mod:`facecloud.batch.job`,
the report in :mod:`facecloud.batch.driver`, the whole in docs/batch.md.
"""

from facecloud.batch.driver import BatchReport, run
from facecloud.batch.manifest import Job, Manifest, ManifestError, Problem, load_manifest, schema

__all__ = [
    "BatchReport",
    "Job",
    "Manifest",
    "ManifestError",
    "Problem",
    "load_manifest",
    "run",
    "schema",
]
