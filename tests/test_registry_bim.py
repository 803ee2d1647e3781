"""The BIM reader registry: a toy reader registered in the test is chosen by name from the config (and by its
suffix under 'auto'), reads through the BIM stage, and its cache token covers exactly what it declares."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydantic import BaseModel, Field

from bim_align.config import resolve_config
from bim_align.errors import InputError
from bim_align.io import bim as bim_io
from bim_align.io.bim import BIM_READERS, BimReader, ReadLimits, load_bim, read_bim, register_bim_reader
from bim_align.io.config import BimConfig
from bim_align.io.ifc import ElementMesh
from bim_align.run_folder import RunFolder


class ToyOptions(BaseModel):
    scale: float = Field(1.0, gt=0)
    """Vertices are multiplied by this."""


def read_toy(path: Path, cfg: BimConfig, limits: ReadLimits, opts: BaseModel | None) -> ElementMesh:
    """'.tri' files: one triangle per line, nine numbers (three vertices), one element per line."""
    rows = np.loadtxt(path, ndmin=2).reshape(-1, 3, 3) * opts.scale
    n = len(rows)
    return ElementMesh(
        rows.reshape(-1, 3),
        np.arange(3 * n).reshape(n, 3),
        np.arange(n, dtype=np.int32),
        [f"t{i}" for i in range(n)],
        ["triangle"] * n,
        cfg.units or "unknown",
        None,
        [str(path)],
    )


@pytest.fixture
def toy_reader():
    reader = register_bim_reader(BimReader("toy", (".tri",), read_toy, fields=("units",), options=ToyOptions))
    yield reader
    del BIM_READERS["toy"]


def _toy_file(path: Path) -> Path:
    path.write_text("0 0 0 4 0 0 0 3 0\n0 0 1 4 0 1 0 3 1\n")
    return path


def test_the_config_names_a_registered_reader_and_the_bim_stage_uses_it(toy_reader, tmp_path):
    src = _toy_file(tmp_path / "model.txt")  # a suffix no reader claims: only the name can choose the toy
    cfg_file = tmp_path / "config.yaml"
    cfg_file.write_text("bim:\n  reader: toy\n  units: m\n  reader_options:\n    toy:\n      scale: 2.0\n")
    cfg = resolve_config("quick", cfg_file).bim
    art = load_bim([str(src)], cfg, RunFolder(tmp_path / "run"))
    mesh = read_bim(art)
    assert art.n_faces == 2 and mesh.element_ids == ["t0", "t1"] and mesh.units == "m"
    np.testing.assert_allclose(mesh.vertices.max(0), [8.0, 6.0, 2.0])  # the toy's own setting applied
    with pytest.raises(InputError, match="unsupported BIM format"):
        load_bim([str(src)], BimConfig(), RunFolder(tmp_path / "run2"))  # 'auto' knows no '.txt'


def test_auto_picks_the_reader_by_suffix_and_the_built_ins_stay(toy_reader, tmp_path):
    tri = _toy_file(tmp_path / "model.tri")
    assert bim_io.bim_reader(tri, BimConfig()) is toy_reader
    assert bim_io.bim_reader(tmp_path / "a.IFC", BimConfig()).name == "ifc"
    assert bim_io.bim_reader(tmp_path / "a.glb", BimConfig()).name == "mesh"
    trimesh.creation.box(extents=[2.0, 2.0, 2.0]).export(tmp_path / "box.ply")
    assert len(bim_io.read_bim_file(tmp_path / "box.ply", BimConfig(reader="mesh")).faces) == 12
    assert len(bim_io.read_bim_file(tri, BimConfig()).faces) == 2
    with pytest.raises(InputError, match="'nosuch' is not a BIM reader.*toy"):
        bim_io.read_bim_file(tri, BimConfig(reader="nosuch"))
    with pytest.raises(ValueError, match="already exists"):
        register_bim_reader(BimReader("ifc", (".ifc",), read_toy))
    with pytest.raises(InputError, match="reader_options.toy"):
        toy_reader.settings(BimConfig(reader_options={"toy": {"scale": -1}}))
    with pytest.raises(InputError, match="has no settings"):
        BIM_READERS["mesh"].settings(BimConfig(reader_options={"mesh": {"x": 1}}))


def test_the_cache_token_covers_what_the_reader_declares(toy_reader, tmp_path):
    tri = _toy_file(tmp_path / "model.tri")
    base = BimConfig()
    token = toy_reader.cache_token(tri, base)
    assert toy_reader.cache_token(tri, base) == token
    assert toy_reader.cache_token(tri, BimConfig(units="mm")) != token  # a declared field
    assert (
        toy_reader.cache_token(tri, BimConfig(reader_options={"toy": {"scale": 3.0}})) != token
    )  # its settings
    assert toy_reader.cache_token(tri, BimConfig(exclude_ids=["x"])) == token  # not read by the toy
    tri.write_text("0 0 0 1 0 0 0 1 0\n")
    assert toy_reader.cache_token(tri, base) != token  # the file's content
    # the mesh reader's sidecars are part of its token
    mesh_reader, ply = BIM_READERS["mesh"], tmp_path / "box.ply"
    trimesh.creation.box().export(ply)
    before = mesh_reader.cache_token(ply, base)
    (tmp_path / "site.json").write_text('{"units": "mm"}')
    assert mesh_reader.cache_token(ply, base) != before
