"""The Triton model configurations are generated from one declaration (disk.triton.configs): the
committed files are what it writes, a changed declaration changes them, and every file it writes
parses as Triton's ModelConfig, with each variant's warm-up shaped by the model it serves."""

import dataclasses
import shutil
import subprocess
import sys

import pytest

from disk.triton import configs as C
from served_models import MODELS, REPO, network_shapes, variants


def _parse(text: str):
    from google.protobuf import text_format
    from tritonclient.grpc import model_config_pb2

    return text_format.Parse(text, model_config_pb2.ModelConfig())


def _replace(items, name, **changes):
    return tuple(dataclasses.replace(x, **changes) if x.name == name else x for x in items)


def test_the_committed_configurations_are_the_generated_ones():
    assert C.check(REPO) == [], "run: python -m disk.triton.configs --write"
    assert C.main(["--check", "--repository", str(REPO)]) == 0


def test_the_declaration_covers_every_configuration_file():
    files = set(C.render())
    on_disk = {f"{m}/{'config.pbtxt' if v == 'default' else f'configs/{v}.pbtxt'}" for m, v in variants()}
    assert files == on_disk
    assert {m.name for m in C.MODELS} == set(MODELS)
    assert all(text.startswith(C.HEADER + "\n") for text in C.render().values())


@pytest.mark.slow
def test_check_exits_1_listing_the_files_that_differ_and_write_fixes_them(tmp_path):
    repo = tmp_path / "model_repository"
    shutil.copytree(REPO, repo, ignore=shutil.ignore_patterns("__pycache__"))
    edited = repo / "trajdit" / "configs" / "gpu.pbtxt"
    edited.write_text(edited.read_text().replace("max_batch_size: 64", "max_batch_size: 32"))
    (repo / "mst" / "config.pbtxt").unlink()
    (repo / "visdit" / "configs" / "stale.pbtxt").write_text('name: "visdit"\n')
    cmd = [sys.executable, "-m", "disk.triton.configs", "--check", "--repository", str(repo)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    listed = sorted(line.rsplit(str(repo) + "/", 1)[1] for line in out.stdout.splitlines())
    assert listed == ["mst/config.pbtxt", "trajdit/configs/gpu.pbtxt", "visdit/configs/stale.pbtxt"]
    assert sorted(C.write(repo)) == ["mst/config.pbtxt", "trajdit/configs/gpu.pbtxt"]
    assert C.check(repo) == ["visdit/configs/stale.pbtxt"]  # a file it does not make is reported, not removed


def test_a_changed_model_declaration_changes_every_variant_of_that_model_only(tmp_path):
    models = _replace(C.MODELS, "mst", max_batch_size=8)
    files = C.render(models)
    assert sorted(C.check(REPO, files)) == sorted(f"mst/{v.filename}" for v in C.VARIANTS)
    C.write(tmp_path, files)
    for v in C.VARIANTS:
        assert _parse((tmp_path / "mst" / v.filename).read_text()).max_batch_size == 8
    # an input added to the declaration is an input of each file
    extra = C.Tensor("EXTRA", "TYPE_FP32", (4,), optional=True)
    (trajdit,) = [m for m in C.MODELS if m.name == "trajdit"]
    files = C.render(_replace(C.MODELS, "trajdit", inputs=(*trajdit.inputs, extra)))
    for v in C.VARIANTS:
        cfg = _parse(files[f"trajdit/{v.filename}"])
        assert [(i.name, list(i.dims), i.optional) for i in cfg.input][-1] == ("EXTRA", [4], True)


def test_a_changed_variant_declaration_changes_that_variants_files_only():
    variants_ = _replace(C.VARIANTS, "gpu", count=2, network_parameters=(C.Param("threads", "4"),))
    files = C.render(variants=variants_)
    assert sorted(C.check(REPO, files)) == sorted(f"{m.name}/configs/gpu.pbtxt" for m in C.MODELS if m.network)
    for m in C.MODELS:
        cfg = _parse(files[f"{m.name}/configs/gpu.pbtxt"])
        assert cfg.instance_group[0].count == (2 if m.network else 1)
        assert ("threads" in cfg.parameters) == m.network


def test_the_warmup_shapes_come_from_the_model_a_variant_serves():
    """A variant serving another model (here the analytic one) warms each network up with that
    model's shapes, as the package computes them (served_models.network_shapes, independently)."""
    pytest.importorskip("tritonclient.grpc")
    files = C.render(variants=_replace(C.VARIANTS, "cpu", serves="analytic"))
    shapes = network_shapes("analytic")
    for m in C.MODELS:
        (sample,) = _parse(files[f"{m.name}/configs/cpu.pbtxt"]).model_warmup or [None]
        if not m.network:
            assert sample is None
            continue
        assert sample.name == "analytic"
        assert {k: list(v.dims) for k, v in sample.inputs.items()} == shapes[m.role]


@pytest.mark.parametrize("rel", sorted(C.render()))
def test_every_generated_file_parses_as_a_model_config(rel):
    pytest.importorskip("tritonclient.grpc")
    from tritonclient.grpc import model_config_pb2 as pb

    text = C.render()[rel]
    cfg = _parse(text)
    model = next(m for m in C.MODELS if m.name == rel.split("/")[0])
    assert cfg.name == model.name and cfg.backend == "python"
    assert [(i.name, pb.DataType.Name(i.data_type), tuple(i.dims), i.optional) for i in cfg.input] == [
        (t.name, t.dtype, t.dims, t.optional) for t in model.inputs
    ]
    assert [(o.name, pb.DataType.Name(o.data_type), tuple(o.dims)) for o in cfg.output] == [
        (t.name, t.dtype, t.dims) for t in model.outputs
    ]
    assert cfg.HasField("dynamic_batching") == model.dynamic_batching
    assert cfg.model_transaction_policy.decoupled == model.decoupled


@pytest.mark.parametrize("model", [m.name for m in C.MODELS])
def test_the_variants_of_a_model_differ_only_in_their_per_variant_parts(model):
    """What the model declares (inputs, outputs, batching) is the same in every variant; the variants
    differ in instance groups, parameters and warm-up only."""
    pytest.importorskip("tritonclient.grpc")
    shared = []
    for v in C.VARIANTS:
        cfg = _parse(C.render()[f"{model}/{v.filename}"])
        for part in ("instance_group", "parameters", "model_warmup"):
            cfg.ClearField(part)
        shared.append(cfg)
    assert all(cfg == shared[0] for cfg in shared)
