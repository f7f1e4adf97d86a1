from pathlib import Path

import numpy as np
import pytest
import scipy.io

from laced import mapfile
from laced.errors import MapFileError, NotFittedError
from laced.import_mat import import_lace_mat
from laced.predictors import History, LacePredictor
from tests.synthetic import random_observations

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference-maps"


def write_reference(tmp_path, k=4, seed=0):
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-5, 5, (k, 2))
    hist = rng.random((25, 36, k))
    hist /= hist.sum(axis=(0, 1))
    idx = rng.integers(1, k + 1, 100).reshape(-1, 1).astype(float)
    s = np.zeros((1, 1), dtype=[("centers", "O"), ("idx", "O"), ("histogram", "O")])
    s[0, 0] = (centers, idx, hist)
    mat = tmp_path / "lace.mat"
    scipy.io.savemat(mat, {"clustered_Laminar_flow": s})
    csv = tmp_path / "div.csv"
    rows = [f"{i + 1},{0.2 + 0.1 * i},{0.05},{centers[i, 0]:.4f},{centers[i, 1]:.4f}" for i in range(k)]
    csv.write_text("cluster_number,kl_divs,js_divs,x,y\n" + "\n".join(reversed(rows)) + "\n")
    return mat, csv, centers, hist, idx


def test_import_synthetic_reference_map(tmp_path):
    mat, csv, centers, hist, idx = write_reference(tmp_path)
    model = import_lace_mat(mat, csv)
    np.testing.assert_allclose(model.cluster_centers_, centers)
    np.testing.assert_allclose(model.laminar_[2], hist[:, :, 2])
    np.testing.assert_allclose(model.kl_, [0.2, 0.3, 0.4, 0.5])
    np.testing.assert_array_equal(model.n_obs_, np.bincount(idx.ravel().astype(int) - 1, minlength=4))
    assert not model.has_running_sums_
    with pytest.raises(NotFittedError, match="cannot be refined"):
        model.partial_fit(random_observations(n=10))
    loaded = mapfile.load(mapfile.save(model, tmp_path / "imp.lace"))
    assert not loaded.has_running_sums_ and loaded.summary()["has_running_sums"] is False
    hist_xy = np.repeat(centers[:1, None, :], 4, axis=1) + np.arange(4)[None, :, None] * [0.01, 0]
    pred = LacePredictor(loaded).predict(History(hist_xy, 1.0), 3, 2, np.random.default_rng(0))
    assert pred.on_map[0, :, 0].all()


def test_import_rejects_mismatched_files(tmp_path):
    mat, csv, *_ = write_reference(tmp_path)
    csv.write_text("cluster_number,kl_divs,js_divs,x,y\n1,0.1,0.1,0,0\n")
    with pytest.raises(MapFileError, match="expected 4 rows"):
        import_lace_mat(mat, csv)
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"not a mat file")
    with pytest.raises(MapFileError):
        import_lace_mat(bad, csv)


@pytest.mark.skipif(not REFERENCE.is_dir(), reason="authors' reference maps (../shared) not present")
def test_import_authors_map():
    model = import_lace_mat(REFERENCE / "lace_laminar_1024.mat", REFERENCE / "lace_divergences_1024.csv")
    assert model.n_clusters_ == 500
    np.testing.assert_allclose(model.laminar_.reshape(500, -1).sum(axis=1), 1.0)
    assert 0.2 < model.kl_.min() and model.kl_.max() < 1.2
    assert model.n_seen_ == 155_884


def test_import_rejects_a_cluster_without_a_distribution(tmp_path):
    # Normalising an all-zero histogram gave NaN probabilities, which the predictor's sampling
    # tables and scores carried on silently; a negative or NaN entry is no distribution either.
    for bad in (0.0, -1.0, np.nan):
        mat, csv, centers, hist, idx = write_reference(tmp_path)
        hist = hist.copy()
        hist[:, :, 2] = 0.0
        hist[3, 4, 2] = bad
        s = np.zeros((1, 1), dtype=[("centers", "O"), ("idx", "O"), ("histogram", "O")])
        s[0, 0] = (centers, idx, hist)
        scipy.io.savemat(mat, {"clustered_Laminar_flow": s})
        with pytest.raises(MapFileError, match="cluster 3"):
            import_lace_mat(mat, csv)


def test_import_rejects_a_divergence_that_is_not_one(tmp_path):
    # beta = 10 ** KL: a NaN KL made NaN headings, a negative one is no KL divergence.
    for bad in ("nan", "-0.5", "inf"):
        mat, csv, *_ = write_reference(tmp_path)
        lines = csv.read_text().splitlines()
        row = lines[1].split(",")
        row[1] = bad
        lines[1] = ",".join(row)
        csv.write_text("\n".join(lines) + "\n")
        with pytest.raises(MapFileError, match=f"kl_divs of cluster {row[0]}"):
            import_lace_mat(mat, csv)
