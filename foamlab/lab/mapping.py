"""The glove-to-tendon mapping (paper Sec. IV).

- :class:`GloveMapping`: kernel ridge regression with a linear kernel from glove
  angles to normalised activations, alpha by cross-validation grouped by pose.
- :func:`evaluate_mapping`: its RMS error on the recordings it was fitted on (as the
  paper reports it) and on poses it never saw.
"""
from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import NotFittedError

__all__ = ["GloveMapping", "evaluate_mapping"]


def _numbers(values, what):
    try:
        return np.asarray(values, float)
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be numbers, got {type(values).__name__} {values!r:.80}") from None


class GloveMapping(RegressorMixin, BaseEstimator):
    """Glove joint angles -> normalised tendon activations: kernel ridge regression
    with a linear kernel (paper Sec. IV), alpha chosen by cross-validation that holds
    out whole poses (``groups``), predictions clipped to [0, 1].

    A scikit-learn estimator: ``get_params``/``set_params``, ``sklearn.base.clone``,
    ``score`` (R^2) and scikit-learn's model selection work on it, and ``predict``
    before ``fit`` raises :class:`~sklearn.exceptions.NotFittedError`.

    Example
    -------
    >>> import numpy as np
    >>> from sklearn.base import clone
    >>> X = np.random.default_rng(0).random((40, 5)); Y = np.clip(X[:, :2] * 0.8, 0, 1)
    >>> m = GloveMapping().fit(X, Y)
    >>> float(np.sqrt(np.mean((m.predict(X) - Y) ** 2))) < 0.01
    True
    >>> clone(m.set_params(cv=3)).get_params()["cv"]
    3
    """

    def __init__(self, alphas=tuple(np.logspace(-6, 2, 17)), cv=5, low=0.0, high=1.0):
        self.alphas, self.cv, self.low, self.high = alphas, cv, low, high

    def fit(self, angles, activations, groups=None):
        from sklearn.kernel_ridge import KernelRidge
        from threadpoolctl import threadpool_limits

        X, Y = _numbers(angles, "glove angles"), _numbers(activations, "activations")
        if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y) or len(X) < 3:
            raise ValueError(f"need (n, n_sensors) angles and (n, n_tendons) activations with n >= 3, "
                             f"got {X.shape} and {Y.shape}")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise ValueError("angles and activations must be finite (is the glove calibrated?)")
        with threadpool_limits(1):      # small problems: extra BLAS threads only contend
            self.alpha_, self.cv_mse_ = _cv_alpha(X, Y, groups, np.asarray(self.alphas, float), self.cv)
            # the linear kernel has no intercept: centre the angles, fit the mean activation
            self.mean_, self.offset_ = X.mean(axis=0), Y.mean(axis=0)
            self.model_ = KernelRidge(kernel="linear", alpha=self.alpha_).fit(X - self.mean_, Y - self.offset_)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, angles) -> np.ndarray:
        if not hasattr(self, "model_"):   # scikit-learn's error (a ValueError and an AttributeError)
            raise NotFittedError("this GloveMapping is not fitted yet: fit the mapping first, "
                                 "fit(angles, activations, groups)")
        X = np.atleast_2d(_numbers(angles, "glove angles"))
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"expected {self.n_features_in_} glove angles, got {X.shape[1]}")
        return np.clip(self.model_.predict(X - self.mean_) + self.offset_, self.low, self.high)


def _cv_alpha(X, Y, groups, alphas, cv):
    """The alpha with the least cross-validated squared error (folds hold out whole
    groups). A linear-kernel ridge model equals primal ridge regression, so each
    fold needs one SVD of its centred angles for every alpha at once."""
    from sklearn.model_selection import GroupKFold, KFold

    n_groups = len(np.unique(groups)) if groups is not None else len(X)
    folds = max(2, min(int(cv), n_groups))
    splitter = GroupKFold(folds) if groups is not None else KFold(folds, shuffle=True, random_state=0)
    sse = np.zeros(len(alphas))
    for tr, te in splitter.split(X, Y, groups):
        mx, my = X[tr].mean(axis=0), Y[tr].mean(axis=0)
        U, sv, Vt = np.linalg.svd(X[tr] - mx, full_matrices=False)
        UtY = U.T @ (Y[tr] - my)
        Xte = (X[te] - mx) @ Vt.T
        for k, alpha in enumerate(alphas):
            pred = Xte @ ((sv / (sv ** 2 + alpha))[:, None] * UtY) + my
            sse[k] += np.sum((np.clip(pred, 0, 1) - Y[te]) ** 2)
    mse = sse / Y.size
    return float(alphas[int(np.argmin(mse))]), mse


def evaluate_mapping(angles, activations, groups, n_splits=5, **params) -> dict:
    """RMS error on normalised activations, two ways: ``train_rms`` (fit on all,
    predict the same recordings, as the paper's 0.0026 most likely is) and
    ``heldout_rms`` (each pose predicted by a mapping that never saw any of its
    repetitions: GroupKFold by pose)."""
    from sklearn.model_selection import GroupKFold

    X, Y, groups = np.asarray(angles, float), np.asarray(activations, float), np.asarray(groups)
    full = GloveMapping(**params).fit(X, Y, groups)
    train = float(np.sqrt(np.mean((full.predict(X) - Y) ** 2)))
    pred = np.zeros_like(Y)
    for tr, te in GroupKFold(min(n_splits, len(np.unique(groups)))).split(X, Y, groups):
        pred[te] = GloveMapping(**params).fit(X[tr], Y[tr], groups[tr]).predict(X[te])
    return {"train_rms": train, "heldout_rms": float(np.sqrt(np.mean((pred - Y) ** 2))),
            "alpha": full.alpha_, "n_recordings": int(len(X)), "n_poses": int(len(np.unique(groups)))}
