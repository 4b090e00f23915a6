"""The evaluation's confidence figures are the service's."""
import numpy as np

from floorloc_trainer.evaluate import spread


def test_peak_mass_and_68_percent_radius_of_a_heatmap():
    p = np.zeros((10, 10))
    p[5, 5], p[5, 8], p[0, 0] = 0.5, 0.3, 0.2
    # 2 px per meter: the peak's 2 m disk (4 px) holds the peak and the cell 3 px away
    s = spread(p, 5, 5, px_per_m=2.0)
    assert np.isclose(s["peak_mass"], 0.8)
    assert np.isclose(s["radius_68_m"], 1.5)  # 0.5 + 0.3 >= 0.68 at 3 px
    s = spread(p, 5, 5, px_per_m=1.0)
    assert np.isclose(s["peak_mass"], 0.5) and np.isclose(s["radius_68_m"], 3.0)


def test_an_evaluation_goes_into_a_manifest_and_nothing_else_changes(tmp_path):
    import json

    from floorloc_trainer.evaluate import write_into_manifest

    manifest = {"format_version": 1, "version": "0.12.0", "stages": {"fusion": {"sha256": "ab"}},
                "evaluation": {"single": {"r_1m": 0.29}}, "weights": {"file": "weights.pt"}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    write_into_manifest(tmp_path, {"single": {"r_1m": 0.248}, "test_floors": 600})
    got = json.loads((tmp_path / "manifest.json").read_text())
    assert list(got) == list(manifest)
    assert got["evaluation"] == {"single": {"r_1m": 0.248}, "test_floors": 600}
    assert {k: v for k, v in got.items() if k != "evaluation"} == {k: v for k, v in manifest.items() if k != "evaluation"}
    assert not list(tmp_path.glob("*.tmp"))
