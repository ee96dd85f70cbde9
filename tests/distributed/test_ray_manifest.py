"""deploy/kuberay/rayservice.yaml: a RayService whose serveConfigV2 passes Ray Serve's own
schema and names gsplatloc's application builder with arguments it accepts (no cluster)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

pytest.importorskip("ray.serve", reason="Ray Serve is not installed: pip install 'gsplatloc[ray]'")
yaml = pytest.importorskip("yaml")

MANIFEST = Path(__file__).resolve().parents[2] / "deploy" / "kuberay" / "rayservice.yaml"


@pytest.fixture(scope="module")
def manifest() -> dict:
    return yaml.safe_load(MANIFEST.read_text())


def test_serve_config_passes_ray_serves_schema(manifest):
    from ray.serve.schema import ServeDeploySchema

    assert manifest["apiVersion"] == "ray.io/v1" and manifest["kind"] == "RayService"
    config = ServeDeploySchema.model_validate(yaml.safe_load(manifest["spec"]["serveConfigV2"]))
    (app,) = config.applications
    assert app.import_path == "gsplatloc.distributed.replica:build_app" and app.route_prefix == "/"
    (dep,) = app.deployments
    assert dep.name == "LocalizerReplica"
    # a replica reserves the CPUs its torch threads use
    opts = dep.ray_actor_options
    assert app.args["threads"] == opts.num_cpus == int(opts.runtime_env["env_vars"]["OMP_NUM_THREADS"])


def test_the_builder_accepts_the_manifests_arguments(manifest):
    from ray.serve import Application

    from gsplatloc.distributed.replica import LocalizerReplica, build_app
    from gsplatloc.serve import ServeConfig

    (app,) = yaml.safe_load(manifest["spec"]["serveConfigV2"])["applications"]
    assert set(app["args"]) - {"map", "threads"} <= {f.name for f in dataclasses.fields(ServeConfig)}
    assert isinstance(build_app(app["args"]), Application)  # binds only: the map loads in the replicas
    assert LocalizerReplica.name == app["deployments"][0]["name"]
    with pytest.raises(ValueError, match="unknown gsplatloc serve args"):
        build_app({**app["args"], "max_qeue": 3})
