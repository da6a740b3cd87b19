from mlflow.tracking import MlflowClient

from dygenc.params import MLflowParams
from dygenc.tracking import artifact_location, ensure_experiment


def test_new_experiments_keep_their_artifacts_beside_the_sqlite_store_wherever_the_stage_runs(tmp_path, monkeypatch):
    """A DVC experiment runs the stages in a temporary copy of the project and deletes it after:
    artifacts under the working directory would go with it."""
    project, elsewhere = tmp_path / "project", tmp_path / "exps" / "tmp1234"
    project.mkdir()
    elsewhere.mkdir(parents=True)
    monkeypatch.chdir(elsewhere)
    cfg = MLflowParams(tracking_uri=f"sqlite:///{project / 'mlflow.db'}", experiment="dygenc", run_name=None, tags={})
    experiment = MlflowClient(cfg.tracking_uri).get_experiment(ensure_experiment(cfg))
    assert experiment.artifact_location == (project / "mlartifacts").as_uri()
    monkeypatch.chdir(project)  # a relative store is the project's
    relative = MLflowParams(tracking_uri="sqlite:///mlflow.db", experiment="dygenc", run_name=None, tags={})
    assert artifact_location(relative) == (project / "mlartifacts").as_uri()
    server = MLflowParams(tracking_uri="http://127.0.0.1:5000", experiment="dygenc", run_name=None, tags={})
    assert artifact_location(server) is None  # a tracking server keeps its own
