"""Robot profile TOMLs: the shipped ones load; unknown keys, wrong types and bad values are errors naming the key
and the file."""

from pathlib import Path

import pytest

from ferry.config import ConfigError
from profiles.profile import PROFILE_DIR, RobotProfile, load_profile


def test_shipped_profiles_load():
    tiago = load_profile(PROFILE_DIR / "tiago_pp.toml")
    assert isinstance(tiago, RobotProfile)
    assert tiago.cpu.cores == 2
    assert tiago.budget.model_file_mb == 150.0
    assert tiago.budget.classifier_mb == pytest.approx(150.0 - 1.16)  # YuNet + Haar files
    assert tiago.frame.rate_hz == 30.0 and tiago.frame.budget_ms == pytest.approx(33.33, abs=0.01)
    assert (tiago.frame.detector, tiago.frame.faces, tiago.frame.size) == ("yunet", 4, (640, 480))
    assert "avx2" in tiago.cpu.isa_required and "avx512_vnni" in tiago.cpu.isa_absent
    assert "lscpu" in tiago.cpu.verify
    assert tiago.accuracy.ci_level == 98 and tiago.accuracy.max_drop_vs_parent == 0.02
    laptop = load_profile("laptop")  # by name, from profiles/
    assert laptop.name == "laptop" and laptop.accuracy.max_drop_vs_parent is None


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


def test_unknown_key_names_key_and_file(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[budget]\nmodel_file_mb = 150.0\nram_gb = 1\n')
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    msg = str(e.value)
    assert "ram_gb" in msg and str(p) in msg and "budget" in msg and "ram_mb" in msg  # lists what is allowed


def test_unknown_table_is_an_error(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[gpu]\ncores = 1\n')
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['gpu'\]"):
        load_profile(p)


@pytest.mark.parametrize("table,line,needle", [
    ("cpu", 'cores = "two"', "cpu.cores: expected an integer"),
    ("cpu", "cores = 2.5", "cpu.cores: expected an integer"),
    ("latency", 'face_p95_ms = "fast"', "latency.face_p95_ms: expected a number"),
    ("measure", "host_isa_must_match = 1", "measure.host_isa_must_match: expected true/false"),
    ("cpu", "isa_required = \"avx2\"", "cpu.isa_required: expected a list"),
])
def test_wrong_types(tmp_path, table, line, needle):
    p = _write(tmp_path, f'name = "x"\n[{table}]\n{line}\n')
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    assert needle in str(e.value) and str(p) in str(e.value)


def test_bad_values_are_all_listed(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[accuracy]\nci_level = 90\nfloor = 1.5\nrecall_bound = "median"\n')
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    msg = str(e.value)
    assert "ci_level must be one of [95, 98], got 90" in msg
    assert "floor must be in [0, 1], got 1.5" in msg
    assert "recall_bound must be one of" in msg and "'median'" in msg
    assert f"{p}.accuracy:" in msg


def test_isa_flags_checked(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[cpu]\nisa_required = ["avx2", "vnni"]\nisa_absent = ["avx2"]\n')
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    assert "unknown flag(s) ['vnni']" in str(e.value) and "both required and absent" in str(e.value)


def test_detector_files_must_fit_budget(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[budget]\nmodel_file_mb = 1.0\ndetector_files_mb = 2.0\n')
    with pytest.raises(ConfigError, match="detector_files_mb must be in"):
        load_profile(p)


def test_missing_profile_lists_known(tmp_path):
    with pytest.raises(ConfigError, match="tiago_pp"):
        load_profile(tmp_path / "nope.toml")


def test_frame_spec_lists_every_bad_value(tmp_path):
    p = _write(tmp_path, 'name = "x"\n[frame]\nrate_hz = -1.0\nfaces = 0\ndetector = "ssd"\nsize = [64, 48]\n'
                         'frames = 5\n')
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    msg = str(e.value)
    for part in ("rate_hz", "faces", "detector", "size", "frames", "frame"):
        assert part in msg, part
