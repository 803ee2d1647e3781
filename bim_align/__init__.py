"""BIM-Align: automatic BIM-to-as-built alignment from multi-view imagery and 3D Gaussian Splatting.

The library is pure and typed: stage functions take pydantic configs and paths, write into a run
folder and return pydantic artifacts. Prefect lives only in the top-level ``tasks`` and ``flows``
packages.
"""

__version__ = "0.1.0"
