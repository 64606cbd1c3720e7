"""``ssr-export`` without Storm: the size bound and its limit, the output folder, the region
boundary refusal, no ε2 needed, nothing half-written (the Storm cross-checks: test_storm.py)."""

import errno
import os

import numpy as np
import pytest

from ssr_torch import InputError, compose_config
from ssr_torch.app.builders import abstraction_from_config
from ssr_torch.app.export import (_max_bytes, exact_successors, export, main, nominal_model,
                              output_paths)
from ssr_torch.storm import (MAX_PROB_CHARS, estimate_export_size, kernel_row_counts,
                             kernel_triplets, product_model)

LINEAR = ["grid.cells=[8,8]"]
# the user's case: a nonlinear model whose ε2 the SSR route refuses on this coarse grid
VDP = ["system=vanderpol", "grid.cells=[12,12]", "solver.backend=exact"]
#: the bound exceeds the files by the lumped goal/fail lines and the probabilities' widths;
#: measured 1.14 (vanderpol 12×12, exact and dense) to 1.23 (linear 12×12 and 8×8)
BOUND_FACTOR = 1.3


def run_main(capsys, argv):
    """(exit status, stdout, stderr) of ``ssr-export argv``."""
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def files_in(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def test_refuses_an_export_above_max_size_and_writes_nothing(tmp_path, capsys):
    code, out, err = run_main(capsys, [str(tmp_path / "m"), "--max-size", "10kB", *LINEAR])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    line = lines[0]
    assert line.startswith("ssr-export: error: --max-size: the export would write up to ")
    # names the option that raises the limit and the knobs that shrink the export
    for knob in ("--max-size", "grid.cells", "grid.inputs_per_axis", "solver.window_mass"):
        assert knob in line
    assert "at most" in out and "transitions" in out  # the estimate, printed before refusing
    assert files_in(tmp_path) == []


def test_max_size_above_the_bound_writes(tmp_path, capsys):
    """The same export under a limit just above its printed bound is written."""
    info = export(compose_config(LINEAR), tmp_path / "m", max_size=10**9)
    code, out, err = run_main(capsys, [str(tmp_path / "n"), "--max-size",
                                       str(info["estimate"]), *LINEAR])
    assert code == 0 and err == ""
    assert files_in(tmp_path) == ["m.drn", "m.lab", "m.tra", "n.drn", "n.lab", "n.tra"]
    with pytest.raises(InputError) as exc:
        export(compose_config(LINEAR), tmp_path / "o", max_size=info["estimate"] - 1)
    assert exc.value.field == "--max-size" and not (tmp_path / "o.drn").exists()


@pytest.mark.parametrize("text, size", [("500MB", 500 * 10**6), ("2GiB", 2 * 2**30),
                                        ("1e9", 10**9), (4096, 4096), ("none", None),
                                        (None, None)])
def test_max_size_reads_sizes(text, size):
    assert _max_bytes(text) == size


@pytest.mark.parametrize("text", ["10kilo", "-1", "0", "GiB"])
def test_max_size_refuses_what_is_not_a_size(text):
    with pytest.raises(InputError) as exc:
        _max_bytes(text)
    assert exc.value.field == "--max-size"


@pytest.mark.parametrize("overrides", [LINEAR, VDP, [*VDP[:2], "solver.backend=dense"]],
                         ids=["linear-exact", "vanderpol-exact", "vanderpol-dense"])
def test_the_estimate_bounds_the_written_files(tmp_path, overrides):
    """Every file is at most its bound and the total within BOUND_FACTOR of the bound; every
    line but the transition lines is counted exactly (the rest of the bound is T_bound lines
    at their widest), and the transitions are at most the bound's."""
    info = export(compose_config(overrides), tmp_path / "m")
    sizes = {ext: os.path.getsize(info[ext]) for ext in ("drn", "tra", "lab")}
    assert info["bytes"] == sum(sizes.values())
    bound = info["estimate_files"]
    for ext in sizes:
        assert sizes[ext] <= bound[ext]
    assert sizes["lab"] == bound["lab"]
    assert info["bytes"] <= info["estimate"] <= BOUND_FACTOR * info["bytes"]
    # the exact part: file bytes minus the actual transition lines = bound minus its lines
    nm = nominal_model(compose_config(overrides))
    succ = exact_successors(nm)
    k, dfa = nm.kernel, nm.dfa
    model = product_model(kernel_triplets(k), k.n_inputs, k.n_cells, succ, dfa.accepting,
                          dfa.sink)
    size = estimate_export_size(kernel_row_counts(k), k.n_inputs, k.n_cells, succ,
                                dfa.accepting, dfa.sink)
    assert size.transitions >= len(model.prob) == info["transitions"]
    width = len(str(model.n_states - 1))
    lines = sum(len(f"\t\t{t} : {w:.17g}\n") for t, w in zip(model.tgt.tolist(),
                                                             model.prob.tolist()))
    head = (tmp_path / "m.drn").read_text().split("@model\n")[0] + "@model\n"
    exact = sizes["drn"] - lines - len(head.encode())
    assert exact == (bound["drn"] - len(head.encode())
                     - size.transitions * (6 + width + MAX_PROB_CHARS))


def test_row_counts_are_the_listed_transitions():
    for overrides in (VDP, [*VDP[:2], "solver.backend=dense"]):
        k = nominal_model(compose_config(overrides)).kernel
        u, n, _, _ = kernel_triplets(k)
        listed = np.bincount(u * k.n_cells + n, minlength=k.n_inputs * k.n_cells)
        np.testing.assert_array_equal(kernel_row_counts(k), listed)


def test_a_missing_folder_is_refused_unless_parents(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "m"
    code, _, err = run_main(capsys, [str(out), *LINEAR])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"the folder {out.parent} does not exist" in err
    assert f"{tmp_path / 'a'} is the first missing one" in err and "--parents" in err
    assert files_in(tmp_path) == []
    code, _, err = run_main(capsys, [str(out), "--parents", *LINEAR])
    assert code == 0 and err == ""
    assert files_in(tmp_path) == ["a", "a/b", "a/b/m.drn", "a/b/m.lab", "a/b/m.tra"]


def test_parents_creates_no_folder_for_a_refused_export(tmp_path, capsys):
    code, _, _ = run_main(capsys, [str(tmp_path / "a" / "m"), "--parents", "--max-size", "1kB",
                                   *LINEAR])
    assert code == 2 and files_in(tmp_path) == []


def test_output_prefix(tmp_path):
    paths = output_paths(tmp_path / "m.drn")
    assert [p.name for p in paths.values()] == ["m.drn", "m.tra", "m.lab"]
    assert output_paths(tmp_path / "run.v2")["drn"].name == "run.v2.drn"
    with pytest.raises(InputError, match="is a folder"):
        output_paths(tmp_path)


def test_a_centre_on_a_box_boundary_names_region_axis_bound_and_centre(tmp_path):
    # 20 cells on [-10, 10]: centres at ±0.5, ±1.5, …; p1.lo[0] = 4.5 is a centre
    cfg = compose_config(["grid.cells=[20,20]", "spec.regions.p1.lo=[4.5,-4.0]"])
    with pytest.raises(InputError) as exc:
        export(cfg, tmp_path / "m")
    msg = str(exc.value)
    assert exc.value.field == "spec.regions.p1"
    assert "region p1" in msg and "on axis 0, at p1.lo[0] = 4.5" in msg
    assert "the centre x = [4.5, " in msg
    assert "fraction of a cell" in msg and "half a cell: 0.5 on axis 0" in msg
    assert files_in(tmp_path) == []


def test_a_centre_on_a_polytope_face_names_the_face(tmp_path):
    regions = ("spec.regions={p1: {H: [[-1.0, 0.0]], b: [-4.5]}, "
               "p2: {lo: [4.0, 0.0], hi: [10.0, 4.0]}}")
    with pytest.raises(InputError) as exc:
        export(compose_config(["grid.cells=[20,20]", regions]), tmp_path / "m")
    msg = str(exc.value)
    assert exc.value.field == "spec.regions.p1"
    assert "region p1: on its face 0" in msg and "b[0] = -4.5" in msg
    assert "the centre x = [4.5, " in msg and "fraction of a cell" in msg


@pytest.mark.parametrize("eps2", ["0.1", "null"])
def test_the_export_needs_no_eps2(tmp_path, eps2):
    """ε2 = 0.1 is below this grid's rounding error, and null is refused for a nonlinear model:
    the SSR route refuses both, the export (ε = 0, δ = 0) writes both."""
    cfg = compose_config([*VDP, f"abstraction.eps2={eps2}"])
    with pytest.raises(InputError) as exc:
        abstraction_from_config(cfg)
    assert exc.value.field == "abstraction.eps2"
    info = export(cfg, tmp_path / "m")
    assert info["transitions"] > 1000 and os.path.getsize(info["drn"]) > 0


def test_conv_is_refused_before_eps2_with_the_fix(tmp_path):
    """vanderpol's own backend is conv: the refusal names solver.backend=exact, not ε2."""
    cfg = compose_config(["system=vanderpol", "grid.cells=[12,12]"])
    with pytest.raises(InputError) as exc:
        export(cfg, tmp_path / "m")
    assert exc.value.field == "solver.backend" and "solver.backend=exact" in str(exc.value)
    assert files_in(tmp_path) == []


def test_a_failed_write_leaves_nothing_and_keeps_the_old_files(tmp_path, monkeypatch):
    (tmp_path / "m.drn").write_text("old\n")

    def full_disk(path, model, header=()):
        with open(path, "w") as fh:
            fh.write("@type: MDP\n")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr("ssr_torch.app.export.write_drn", full_disk)
    with pytest.raises(InputError) as exc:
        export(compose_config(LINEAR), tmp_path / "m")
    assert exc.value.field == "OUT" and "No space left on device" in str(exc.value)
    assert files_in(tmp_path) == ["m.drn"] and (tmp_path / "m.drn").read_text() == "old\n"


def test_bad_overrides_are_one_line(tmp_path, capsys):
    code, _, err = run_main(capsys, [str(tmp_path / "m"), "solver.tol=abc"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "solver.tol" in err
    assert files_in(tmp_path) == []
