"""Procedural construction-site UAV surveys with ground truth (tests, demo, benchmarks).

``generate.generate_survey`` writes a survey folder; ``zoo.generate_zoo_survey`` writes one of the
site zoo (flat roofs, masonry, steel, scaffold, cranes, huts, basements, unbuilt floors, facade-only
and near-symmetric BIMs; seeds 1000-1011 are the frozen validation split);
``real_facade.build_real_facade_case`` makes the real-photo facade case; ``load_survey`` reads any
of them back.
"""

from bim_align.synthetic.survey import SyntheticSurvey, load_survey

__all__ = ["SyntheticSurvey", "load_survey"]
