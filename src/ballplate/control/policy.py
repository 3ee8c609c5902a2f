"""A learned policy as an outer controller: ``--controller policy:PATH``.

The policy maps the observation the learning environments give
(:mod:`ballplate.gym`, docs/gym.md) to a normalised plate-angle reference in
[-1, 1]^2; times :data:`TILT_SCALE` it is the tilt reference (rad) the loop
sends to the board.  In the loop the observation is formed from the estimator's
output (:class:`~ballplate.control.estimate.Estimate`: position and velocity
predicted to the time the command acts, encoder tilt) and the reference; in the
environments from the simulated estimator's view (:func:`ballplate.gym.kernels.observe`),
with the same layout and scales (:func:`observation`).

Policy files, by suffix:

* ``.npz``: a multilayer perceptron in plain numpy arrays (:class:`MLPPolicy`):
  ``W0, b0, W1, b1, ...`` (``W`` is (out, in)), ``activation`` (``tanh`` or
  ``relu``, between layers), optional ``obs_mean``, ``obs_var``, ``obs_clip``
  (an observation normaliser).  No dependency beyond numpy; what
  ``examples/train_ppo.py`` writes.
* ``.onnx``: any ONNX model from observation (1, 12) float32 to action (1, 2),
  run by onnxruntime (the ``ballplate[rl]`` extra); :func:`mlp_to_onnx` writes one.
* ``.zip``: a stable-baselines3 model (PPO, SAC, TD3, A2C) trained on the raw
  observations, deterministic actions (the ``ballplate[rl]`` extra, with torch);
  a model trained behind ``VecNormalize`` goes through ``.npz`` instead, which
  carries the normaliser.

Examples
--------
A linear policy (a PD law on the observation) written as an ``.npz`` file:

>>> import numpy as np, tempfile, os
>>> from ballplate.control.estimate import Estimate
>>> from ballplate.control.reference import RefPoint
>>> from ballplate.model.params import RigParams
>>> W = np.zeros((2, OBS_LEN)); W[0, 1], W[0, 3], W[1, 0], W[1, 2] = 1.0, 1.0, -1.0, -1.0
>>> path = os.path.join(tempfile.mkdtemp(), "pd.npz")
>>> save_mlp(path, [W], [np.zeros(2)])
>>> ctl = PolicyController(RigParams(), load_policy(path), path)
>>> z = np.zeros(2)
>>> est = Estimate(t=0.0, position=np.array([0.01, 0.0]), velocity=z, std=z, tilt=z,
...                measured=z, fresh=True, status="tracking", model_position=z,
...                model_velocity=z)
>>> ctl.update(0.0, est, RefPoint(z, z, z)).round(4)   # ball 10 mm +x: tilt beta < 0
array([ 0.  , -0.01])
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ballplate.errors import ControlError

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint
    from ballplate.model.params import RigParams

TILT_SCALE = 0.1
"""Plate-angle reference per unit action, rad (5.7 degrees; the board clamps at
``limits.tilt_max``).  Assumption: the tilts a positioning move needs, with room."""
POS_SCALE = 0.1
"""Observation scale of positions, m (the plate's half width is 0.15 m)."""
VEL_SCALE = 0.5
"""Observation scale of velocities, m/s."""
INT_SCALE = 0.02
"""Observation scale of the error integral, m s."""
INT_MAX = 0.1
"""The error integral is clipped to +- this, m s (anti-windup)."""
OBS_CLIP = 10.0
"""Observations are clipped to +- this (scaled units)."""
OBS_LEN = 12
"""Observation length; layout in :func:`observation`."""
OBS_NAMES = ("err_x", "err_y", "verr_x", "verr_y", "tilt_alpha", "tilt_beta",
             "target_x", "target_y", "target_vx", "target_vy", "int_x", "int_y")
"""Names of the observation's entries (see :func:`observation`)."""


def observation(position: Any, velocity: Any, tilt: Any, target: Any,
                target_velocity: Any, integral: Any = (0.0, 0.0)) -> np.ndarray:
    """The policy's observation, float32 (``OBS_LEN``,).

    Parameters
    ----------
    position, velocity : (2,)
        Estimated ball position (m) and velocity (m/s), plate frame, at the time
        the command acts.
    tilt : (2,)
        Encoder tilt (alpha, beta), rad.
    target, target_velocity : (2,)
        Reference position (m) and velocity (m/s).
    integral : (2,)
        Integral of the position error ``p - r`` over the run, m s (clipped to ``INT_MAX``).

    Returns
    -------
    numpy.ndarray
        ``[(p - r) / POS_SCALE, (v - r') / VEL_SCALE, tilt / TILT_SCALE, r / POS_SCALE,
        r' / VEL_SCALE, integral / INT_SCALE]``, clipped to ``+- OBS_CLIP``.

    Examples
    --------
    >>> observation([0.01, 0.0], [0.0, 0.05], [0.01, 0.0], [0.0, 0.0], [0.0, 0.0]).round(2)
    array([0.1, 0. , 0. , 0.1, 0.1, 0. , 0. , 0. , 0. , 0. , 0. , 0. ], dtype=float32)
    """
    p, v, th = (np.asarray(a, float) for a in (position, velocity, tilt))
    r, rv = np.asarray(target, float), np.asarray(target_velocity, float)
    out = np.concatenate([(p - r) / POS_SCALE, (v - rv) / VEL_SCALE, th / TILT_SCALE,
                          r / POS_SCALE, rv / VEL_SCALE, np.asarray(integral, float) / INT_SCALE])
    return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)


# ==== policies ================================================================================
class MLPPolicy:
    """A multilayer perceptron in numpy: ``a = W_n f(... f(W_0 x + b_0) ...) + b_n``.

    Parameters
    ----------
    weights, biases : sequence of numpy.ndarray
        Per layer ``W`` (out, in) and ``b`` (out,); the first takes ``OBS_LEN`` inputs,
        the last gives 2 outputs.
    activation : {"tanh", "relu"}
        Between layers (none after the last).
    obs_mean, obs_var : (OBS_LEN,), optional
        Observation normaliser ``(x - mean) / sqrt(var + 1e-8)``, clipped to ``+- obs_clip``.
    obs_clip : float
    """

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray],
                 activation: str = "tanh", obs_mean: Any = None, obs_var: Any = None,
                 obs_clip: float = 10.0) -> None:
        if activation not in ("tanh", "relu"):
            raise ControlError(f"MLP policy: activation must be tanh or relu, got {activation!r}")
        self.weights = [np.asarray(w, float) for w in weights]
        self.biases = [np.asarray(b, float) for b in biases]
        shapes_ok = (len(self.weights) == len(self.biases) >= 1
                     and self.weights[0].ndim == 2 and self.weights[0].shape[1] == OBS_LEN
                     and self.weights[-1].shape[0] == 2
                     and all(w.ndim == 2 and b.shape == (w.shape[0],)
                             for w, b in zip(self.weights, self.biases, strict=True))
                     and all(a.shape[0] == b.shape[1]
                             for a, b in zip(self.weights[:-1], self.weights[1:], strict=True)))
        if not shapes_ok:
            raise ControlError(f"MLP policy: layer shapes {[w.shape for w in self.weights]} do "
                               f"not map {OBS_LEN} observations to 2 actions")
        self.activation = activation
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, float)
        self.obs_var = None if obs_var is None else np.asarray(obs_var, float)
        self.obs_clip = float(obs_clip)

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        """The observation after the normaliser (itself without one)."""
        x = np.asarray(obs, float)
        if self.obs_mean is None or self.obs_var is None:
            return x
        return np.clip((x - self.obs_mean) / np.sqrt(self.obs_var + 1e-8),
                       -self.obs_clip, self.obs_clip)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action(s) for observation(s) (..., OBS_LEN): (..., 2), unclipped."""
        x = self.normalise(obs)
        f = np.tanh if self.activation == "tanh" else (lambda z: np.maximum(z, 0.0))
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w.T + b
            if i < last:
                x = f(x)
        return x


def save_mlp(path: str | Path, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray],
             activation: str = "tanh", obs_mean: Any = None, obs_var: Any = None,
             obs_clip: float = 10.0, **meta: str) -> None:
    """Write an :class:`MLPPolicy` as an ``.npz`` file (``meta``: strings kept beside it)."""
    MLPPolicy(weights, biases, activation, obs_mean, obs_var, obs_clip)  # checks the shapes
    arrays: dict[str, Any] = {f"W{i}": np.asarray(w, np.float32) for i, w in enumerate(weights)}
    arrays.update({f"b{i}": np.asarray(b, np.float32) for i, b in enumerate(biases)})
    arrays["activation"] = np.array(activation)
    arrays["obs_clip"] = np.array(float(obs_clip))
    if obs_mean is not None and obs_var is not None:
        arrays["obs_mean"] = np.asarray(obs_mean, np.float64)
        arrays["obs_var"] = np.asarray(obs_var, np.float64)
    arrays.update({f"meta_{k}": np.array(str(v)) for k, v in meta.items()})
    np.savez(path, **arrays)


def _load_npz(path: Path) -> MLPPolicy:
    try:
        with np.load(path, allow_pickle=False) as z:
            n = sum(1 for k in z.files if k.startswith("W") and k[1:].isdigit())
            if n == 0:
                raise ControlError(f"{path}: no layers W0, b0, ... in this .npz policy")
            missing = [f"{c}{i}" for i in range(n) for c in "Wb" if f"{c}{i}" not in z.files]
            if missing:
                raise ControlError(f"{path}: missing {', '.join(missing)}")
            return MLPPolicy([z[f"W{i}"] for i in range(n)], [z[f"b{i}"] for i in range(n)],
                             str(z["activation"]) if "activation" in z.files else "tanh",
                             z["obs_mean"] if "obs_mean" in z.files else None,
                             z["obs_var"] if "obs_var" in z.files else None,
                             float(z["obs_clip"]) if "obs_clip" in z.files else 10.0)
    except ControlError as exc:
        if str(path) in str(exc):
            raise
        raise ControlError(f"{path}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise ControlError(f"{path}: not a readable .npz policy ({exc})") from None


class OnnxPolicy:
    """An ONNX model (observation (1, OBS_LEN) float32 -> action (1, 2)) run by onnxruntime."""

    def __init__(self, path: str | Path) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise ControlError(f"{path}: running an .onnx policy needs onnxruntime "
                               "(pip install 'ballplate[rl]')") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ControlError(f"{path}: not a loadable ONNX model ({exc})") from None
        self.input = self.session.get_inputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32).reshape(-1, OBS_LEN)
        return np.asarray(self.session.run(None, {self.input: x})[0], float).reshape(-1, 2)[0]


class SB3Policy:
    """A stable-baselines3 model (``.zip``), deterministic actions."""

    ALGOS = ("PPO", "SAC", "TD3", "A2C")

    def __init__(self, path: str | Path) -> None:
        try:
            import stable_baselines3 as sb3
        except ImportError:
            raise ControlError(f"{path}: running a .zip policy needs stable-baselines3 "
                               "(pip install 'ballplate[rl]')") from None
        errors = []
        for algo in self.ALGOS:
            try:
                self.model = getattr(sb3, algo).load(str(path), device="cpu")
                break
            except Exception as exc:  # a model of another algorithm, or not a model
                errors.append(f"{algo}: {exc}")
        else:
            raise ControlError(f"{path}: not a stable-baselines3 model of "
                               f"{'/'.join(self.ALGOS)} ({errors[0]})")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        act, _ = self.model.predict(np.asarray(obs, np.float32), deterministic=True)
        return np.asarray(act, float).reshape(2)


LOADERS: Mapping[str, Callable[[Path], Callable[[np.ndarray], np.ndarray]]] = {
    ".npz": _load_npz, ".onnx": OnnxPolicy, ".zip": SB3Policy,
}
"""Policy file suffix -> loader."""


def load_policy(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """The policy in a file, by suffix (see the module docstring).

    Raises
    ------
    ControlError
        No such file, an unknown suffix, or a file that is not a policy (one line).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise ControlError(f"policy file '{path}' not found (controller policy:PATH)")
    loader = LOADERS.get(path.suffix.lower())
    if loader is None:
        raise ControlError(f"policy file '{path}': unknown suffix (use "
                           f"{', '.join(LOADERS)})")
    return loader(path)


def mlp_to_onnx(policy: MLPPolicy, path: str | Path) -> None:
    """Write an :class:`MLPPolicy` as an ONNX model (needs the ``onnx`` package).

    The graph: the normaliser (if any), then per layer ``Gemm`` and the activation;
    input ``obs`` (batch, OBS_LEN) float32, output ``action`` (batch, 2).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []
    x = "obs"

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value, np.float32), name))
        return name

    if policy.obs_mean is not None and policy.obs_var is not None:
        nodes.append(helper.make_node("Sub", [x, const("mean", policy.obs_mean)], ["centred"]))
        std = np.sqrt(policy.obs_var + 1e-8)
        nodes.append(helper.make_node("Div", ["centred", const("std", std)], ["scaled"]))
        nodes.append(helper.make_node("Clip", ["scaled", const("lo", -policy.obs_clip),
                                               const("hi", policy.obs_clip)], ["normed"]))
        x = "normed"
    last = len(policy.weights) - 1
    for i, (w, b) in enumerate(zip(policy.weights, policy.biases, strict=True)):
        out = "action" if i == last else f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, const(f"W{i}", w), const(f"b{i}", b)],
                                      [out if i == last else f"z{i}"], transB=1))
        if i < last:
            act = "Tanh" if policy.activation == "tanh" else "Relu"
            nodes.append(helper.make_node(act, [f"z{i}"], [out]))
        x = out
    graph = helper.make_graph(
        nodes, "ballplate_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", OBS_LEN])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 2])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


# ==== the controller ==========================================================================
class PolicyController:
    """A learned policy as an outer controller (the :class:`~ballplate.interfaces.Controller`
    interface): estimate and reference in, plate-angle reference (alpha, beta) out, rad.

    Parameters
    ----------
    params : RigParams
        Unused by the policy (it learned its own model); kept for the registry's signature.
    policy : callable
        Observation (``OBS_LEN``,) float32 -> action (2,), from :func:`load_policy`.
    path : str
        Where the policy came from (for the name).
    """

    step_smooth_time = 0.0
    """A step reference is used as it is (the policy was trained on steps)."""

    def __init__(self, params: RigParams, policy: Callable[[np.ndarray], np.ndarray],
                 path: str = "") -> None:
        self.params = params
        self.policy = policy
        self.path = str(path)
        self.name = f"policy:{path}" if path else "policy"
        self.reset()

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        """Plate-angle reference (alpha, beta), rad, from the estimate at ``t`` s.

        The error integral advances by the error times the time since the last
        update (none at the first), clipped to ``+- INT_MAX``, as in the environments.
        """
        err = np.asarray(estimate.position, float) - np.asarray(reference.position, float)
        if self._t_prev is not None:
            self.integral = np.clip(self.integral + err * (t - self._t_prev), -INT_MAX, INT_MAX)
        self._t_prev = float(t)
        obs = observation(estimate.position, estimate.velocity, estimate.tilt,
                          reference.position, reference.velocity, self.integral)
        a = np.asarray(self.policy(obs), float).reshape(2)
        if not np.all(np.isfinite(a)):
            raise ControlError(f"{self.name}: the policy gave a non-finite action {a.tolist()}")
        return np.clip(a, -1.0, 1.0) * TILT_SCALE

    def reset(self) -> None:
        """Clear the error integral (ball lost, new run)."""
        self.integral = np.zeros(2)
        self._t_prev: float | None = None


def build_policy_controller(params: RigParams, gains: Mapping[str, Any], *,
                            argument: str) -> PolicyController:
    """Registry entry of ``policy:PATH``: the policy in file ``argument``."""
    return PolicyController(params, load_policy(argument), argument)


__all__ = [
    "INT_MAX",
    "INT_SCALE",
    "LOADERS",
    "OBS_CLIP",
    "OBS_LEN",
    "OBS_NAMES",
    "POS_SCALE",
    "TILT_SCALE",
    "VEL_SCALE",
    "MLPPolicy",
    "OnnxPolicy",
    "PolicyController",
    "SB3Policy",
    "build_policy_controller",
    "load_policy",
    "mlp_to_onnx",
    "observation",
    "save_mlp",
]
