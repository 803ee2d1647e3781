"""Displaced-element truth in the site zoo (issue 17): opt-in, exact, and the default zoo unchanged."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from bim_align.synthetic.config import SynthConfig
from bim_align.synthetic.zoo import generate_zoo_survey, make_zoo_site, zoo_site
from bim_align.synthetic.zoo_displace import DISPLACE_RANGE_CM, dominant_normal

TINY = SynthConfig(
    n_images=4, width=128, height=96, atlas_size=256, supersample=1, n_correspondences_per_image=4, n_pairs=10
)

SEED3_TINY_SHA256 = "b09b471d3738bd2324e834529a75a106b8282f602fee5591df568369935a9e49"
"""Digest of zoo seed 3's TINY survey as written before the displacement option existed. A deliberate
change of the zoo's output must bump ZOO_VERSION and update this digest (print ``survey_digest``)."""


def survey_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def test_displaced_elements_move_by_their_recorded_vector_and_nothing_else_changes() -> None:
    spec = zoo_site(3)
    base = make_zoo_site(spec)
    moved = make_zoo_site(spec, displace=4)
    assert not base.displaced and len(moved.displaced) == 4
    idx = {d.index for d in moved.displaced}
    others = [k for k in range(len(base.deviation)) if k not in idx]
    # Every other element keeps its as-built placement, and the scene around the building is unchanged.
    np.testing.assert_array_equal(base.deviation[others], moved.deviation[others])
    assert base.clutter == moved.clutter
    assert base.site.vertices.shape == moved.site.vertices.shape
    for d in moved.displaced:
        e = moved.building.elements[d.index]
        assert e.in_bim and e.in_scene and e.element.ifc_class != "IfcWindow"
        assert DISPLACE_RANGE_CM[0] <= d.magnitude_cm <= DISPLACE_RANGE_CM[1]
        T = moved.deviation[d.index]
        v = e.element.vertices
        centre_shift = (v @ T[:3, :3].T + T[:3, 3]).mean(0) - v.mean(0)
        np.testing.assert_allclose(centre_shift, d.vector_m, atol=1e-12)
        # Along the element's dominant face normal: the direction a survey can observe.
        n = dominant_normal(v, e.element.faces)
        assert np.isclose(abs(float(n @ d.vector_m)), np.linalg.norm(d.vector_m))
        np.testing.assert_array_equal(T[:3, :3], base.deviation[d.index][:3, :3])  # its tilt is kept


def test_site_json_records_the_displacements_and_the_bim_file_does_not_move(tmp_path: Path) -> None:
    a, b = tmp_path / "plain", tmp_path / "moved"
    generate_zoo_survey(a, 3, TINY)
    generate_zoo_survey(b, 3, TINY, displace=3)
    sa, sb = (json.loads((d / "site.json").read_text()) for d in (a, b))
    assert "bim_displaced" not in sa
    disp = sb.pop("bim_displaced")
    assert len(disp) == 3
    for eid, d in disp.items():
        assert sb["bim_element_roles"][eid] in ("structure", "roof")
        assert eid not in sb["bim_not_on_site"]
        assert np.isclose(np.linalg.norm(d["vector_cm"]), d["magnitude_cm"], atol=1e-3)
        assert DISPLACE_RANGE_CM[0] <= d["magnitude_cm"] <= DISPLACE_RANGE_CM[1]
    # The as-built deviation summary covers the displaced elements too; nothing else in the truth changes.
    assert sb.pop("asbuilt_deviation_m")["max"] >= sa.pop("asbuilt_deviation_m")["max"]
    assert sa == sb
    for f in ("bim/model.obj", "bim/model_elements.json", "cameras.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # The rendered site does change: the displaced elements stand where they were moved to.
    assert (a / "site_mesh.ply").read_bytes() != (b / "site_mesh.ply").read_bytes()
    assert survey_digest(a) == SEED3_TINY_SHA256, "the default zoo output changed (see SEED3_TINY_SHA256)"
