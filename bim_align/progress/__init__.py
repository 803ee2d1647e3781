"""Per-element construction progress under the final alignment, and the survey in the BIM's frame (issue 17).

``run_progress`` (stage.py) is the stage; ``assess_elements`` (assess.py) the pure computation:
visibility by ray casting (visibility.py), support and deviation from the as-built cloud
(evidence.py), the status rule (status.py). Outputs: records.py (elements.json/csv),
ifc_progress.py (progress.ifc), bim_frame.py (LAS/PLY/COLMAP in BIM coordinates).
"""
