"""Built-in analytic materials: valid tables with the physics they claim."""

import numpy as np
import pytest

from gonio.reconstruction.geometry import geometric_valid_mask, valid_mask
from gonio.reconstruction.grid import TABLE_SHAPE
from gonio.reconstruction.materials import BUILTIN, builtin_table, is_builtin, load_material
from gonio.reconstruction.merl import write_merl


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_builtin_tables_are_complete_and_finite(name):
    table = builtin_table(name)
    assert table.shape == TABLE_SHAPE
    assert np.all(np.isfinite(table))
    np.testing.assert_array_equal(valid_mask(table), geometric_valid_mask())


def test_rough_metal_peak_is_the_ggx_formula_at_normal_incidence():
    # wi = wo = n: D = 1/(pi alpha^2), G = 1, F = F0, spec = D G F / 4.
    alpha = 0.3
    expected = np.array([1.0, 0.78, 0.34]) / (np.pi * alpha**2) / 4
    np.testing.assert_allclose(builtin_table("rough-metal")[0, 0, 0], expected, rtol=1e-9)


def test_glossy_plastic_has_a_peak_and_a_diffuse_floor():
    table = builtin_table("glossy-plastic")
    peak, off_peak = table[0, 10, 90], table[60, 10, 90]
    assert np.all(peak > 3 * off_peak)
    assert peak[2] > 10 * off_peak[2], "the coat's highlight is white over a red base"
    assert off_peak[0] > 4 * off_peak[2], "the base is red"


def test_fabric_brightens_at_grazing_half_vectors():
    table = builtin_table("fabric")
    assert table[85, 5, 90, 1] > table[5, 5, 90, 1]


def test_unknown_builtin_names_the_choices():
    with pytest.raises(KeyError, match="glossy-plastic"):
        builtin_table("velvet")


def test_a_material_is_a_builtin_name_unless_a_file_of_that_name_exists(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert is_builtin("fabric") and not is_builtin("fabric.binary") and not is_builtin("velvet")
    table = builtin_table("fabric")
    assert np.array_equal(load_material("fabric"), table)
    other = builtin_table("rough-metal")
    write_merl(tmp_path / "fabric", other)  # a file called like a built-in is what the user meant
    assert not is_builtin("fabric")
    np.testing.assert_allclose(load_material("fabric"), other, rtol=1e-6)

