"""Procedural construction-site UAV surveys with ground truth (tests, demo, benchmarks).

``generate.generate_survey`` writes a survey folder; ``load_survey`` reads it back.
"""

from bim_align.synthetic.survey import SyntheticSurvey, load_survey

__all__ = ["SyntheticSurvey", "load_survey"]
