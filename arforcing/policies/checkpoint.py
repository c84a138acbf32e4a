"""Policy weights on disk: our model directories, and the published GNM / NoMaD checkpoints.

Our format (a directory, `utils.artifacts` kind `policy`; 0.1 wrote "arforcing-policy", version 1):
`config.json` {"format": "arforcing.policy/1", "policy": {kind, fields...}, ...metadata} and
`model.safetensors` (plus `ema.safetensors` in training checkpoints, which `load_policy` prefers).
`load_policy` also accepts a training run directory (its latest checkpoint).

Published checkpoints are pickles and never run code here:
- `nomad.pth` is a bare state dict: `torch.load(weights_only=True)`.
- `gnm_large.pth` is a dict {epoch, model, optimizer, ...} whose `model` is a pickled `nn.Module`
  of `vint_train.*` / `gnm_train.*` classes, which `weights_only=True` refuses. `read_pickled_module`
  reads it with `RestrictedUnpickler`: module classes (vint_train, gnm_train, torch.nn, torchvision,
  torch.optim) become inert stubs that only record their attributes, tensors are rebuilt by torch's
  own rebuild functions, a few data constructors are allowed (set, dict, defaultdict, torch.device,
  numpy scalars, protocol 2's bytes), and any other global (os.system, builtins.eval, ...) is
  refused. A model saved inside nn.DataParallel loses its `module.` prefix.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from arforcing.policies.registry import PolicyConfig, build_policy, get_policy_config, policy_config_from_dict
from arforcing.utils.artifacts import Artifact, CheckpointError, manifest, resolve
from arforcing.utils.digest import file_record, verify_weights
from arforcing.utils.io import atomic_save_safetensors, atomic_write_json

STUB_PREFIXES = ("vint_train.", "gnm_train.", "torch.nn.", "torchvision.", "torch.optim.")
_TENSOR_GLOBALS = {
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"),
    ("collections", "OrderedDict"),
    ("torch", "Size"),
    ("builtins", "set"),  # protocol 2 pickles sets (a module's _non_persistent_buffers_set) by REDUCE
    ("builtins", "frozenset"),
    ("collections", "defaultdict"),  # an optimizer's state: defaultdict(dict)
    ("builtins", "dict"),
    ("torch", "device"),  # DataParallel's device_ids / src_device_obj
    # the training loop stores np.mean(...) next to the model: a numpy scalar from its dtype and raw bytes
    ("numpy", "dtype"),
    ("_codecs", "encode"),  # how protocol 2 spells bytes (the scalar's raw data)
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
}


# ------------------------------------------------------------------------------ our directories
def save_policy(directory: str | Path, model: torch.nn.Module, config: PolicyConfig, *,
                ema: dict[str, torch.Tensor] | None = None, metadata: dict | None = None) -> Path:
    """Write `config.json` and `model.safetensors` (and `ema.safetensors` when given), atomically."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = model.state_dict() if isinstance(model, torch.nn.Module) else model
    files = {}
    for name, tensors in (("model", state), ("ema", ema)):
        if tensors is not None:
            file = directory / f"{name}.safetensors"
            atomic_save_safetensors(file, {k: v.detach().contiguous().cpu() for k, v in tensors.items()})
            files[file.name] = file_record(file)
    write_policy_config(directory, config, {**(metadata or {}), "files": files})
    return directory


def write_policy_config(directory: str | Path, config: PolicyConfig, metadata: dict | None = None) -> None:
    atomic_write_json(Path(directory) / "config.json", manifest("policy", policy=config.to_dict(), **(metadata or {})))


def policy_config(artifact: Artifact) -> PolicyConfig:
    """The policy a `policy` artifact's config.json records."""
    if "policy" not in artifact.meta:
        raise CheckpointError(f"{artifact.manifest}: no 'policy' section (the policy's kind and fields)")
    return policy_config_from_dict(artifact.meta["policy"], str(artifact.manifest))


def load_policy(path: str | Path, *, which: str = "ema", device: str | torch.device = "cpu"):
    """(model in eval mode, config, directory) from a policy dir or a training run (EMA weights by default,
    the model weights where there are none)."""
    from arforcing.models.checkpoint import read_safetensors

    artifact = resolve(path, "policy")
    config = policy_config(artifact)
    file = artifact.weights("model" if which == "ema" and "ema" not in artifact.files else which)
    verify_weights(file, unrecorded=False)  # against state.json (a run) or config.json (an import)
    state = read_safetensors(file)
    model = build_policy(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{file}: the weights do not fit the policy in {artifact.manifest}: "
                              f"{str(err).splitlines()[0]}") from err
    return model.to(device).eval(), config, artifact.directory


# ------------------------------------------------------------------------------ published pickles
class _Stub:
    """Stands in for a pickled class: records the state pickle gives it, runs nothing."""

    _stub_name = "?"

    def __setstate__(self, state: Any) -> None:
        self.__dict__["_stub_state"] = state

    @property
    def state(self) -> dict:
        st = self.__dict__.get("_stub_state", {})
        return st if isinstance(st, dict) else {}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles a torch zip checkpoint's `data.pkl` with only tensors and inert class stubs."""

    def __init__(self, file, archive: zipfile.ZipFile, prefix: str, source: str):
        super().__init__(file)
        self.archive, self.prefix, self.source = archive, prefix, source
        self.stubs: dict[str, type] = {}

    def find_class(self, module: str, name: str):
        module = "builtins" if module == "__builtin__" else module  # protocol 2 spells Python 2's name
        if (module, name) in _TENSOR_GLOBALS:
            return getattr(__import__(module, fromlist=[name]), name)
        if module == "torch" and name.endswith("Storage") and isinstance(getattr(torch, name, None), type):
            return getattr(torch, name)
        if module.startswith(STUB_PREFIXES) or module in ("vint_train", "gnm_train"):
            key = f"{module}.{name}"
            if key not in self.stubs:
                self.stubs[key] = type(name, (_Stub,), {"_stub_name": key})
            return self.stubs[key]
        raise pickle.UnpicklingError(f"{self.source}: refusing to load global {module}.{name} (only tensors and "
                                     f"module classes of {', '.join(STUB_PREFIXES)} are read, as inert stubs)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"{self.source}: unexpected persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        with warnings.catch_warnings():  # the legacy storage classes warn on every attribute access
            warnings.simplefilter("ignore", UserWarning)
            dtype = getattr(storage_type, "dtype", storage_type)
        if not isinstance(dtype, torch.dtype):
            raise pickle.UnpicklingError(f"{self.source}: storage {key} has no dtype ({storage_type!r})")
        raw = self.archive.read(f"{self.prefix}data/{key}")
        size = torch.empty((), dtype=dtype).element_size()
        if len(raw) != numel * size:
            raise pickle.UnpicklingError(f"{self.source}: storage {key} has {len(raw)} bytes, expected {numel * size}")
        buffer = torch.frombuffer(bytearray(raw), dtype=torch.uint8) if raw else torch.empty(0, dtype=torch.uint8)
        untyped = buffer.untyped_storage()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return torch.storage.TypedStorage(wrap_storage=untyped, dtype=dtype, _internal=True)


def read_restricted(path: str | Path) -> Any:
    """The object of a torch zip checkpoint, read by `RestrictedUnpickler`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file does not exist")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a torch zip checkpoint (legacy tar/pickle files are not supported)")
    with zipfile.ZipFile(path) as archive:
        pkls = [n for n in archive.namelist() if n.endswith("data.pkl")]
        if len(pkls) != 1:
            raise CheckpointError(f"{path}: expected one data.pkl in the archive, found {pkls}")
        prefix = pkls[0][: -len("data.pkl")]
        try:
            with archive.open(pkls[0]) as f:
                return RestrictedUnpickler(f, archive, prefix, str(path)).load()
        except pickle.UnpicklingError as err:  # a refused global names the file already
            text = str(err)
            raise CheckpointError(text if text.startswith(str(path)) else f"{path}: {text}") from None
        except (EOFError, KeyError, ValueError, zipfile.BadZipFile, AttributeError, TypeError) as err:
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(err).__name__}: {err}); it may be "
                                  "truncated or damaged") from None


def stub_state_dict(module: _Stub, prefix: str = "") -> dict[str, torch.Tensor]:
    """The state dict a pickled module tree would give: persistent parameters and buffers, recursively."""
    st = module.state
    out: dict[str, torch.Tensor] = {}
    skip = set(st.get("_non_persistent_buffers_set", ()) or ())
    for group in ("_parameters", "_buffers"):
        for name, value in (st.get(group) or {}).items():
            if value is not None and name not in skip:
                out[prefix + name] = value.detach() if isinstance(value, torch.Tensor) else value
    for name, child in (st.get("_modules") or {}).items():
        if isinstance(child, _Stub):
            out.update(stub_state_dict(child, f"{prefix}{name}."))
    return out


def read_pickled_module(path: str | Path) -> dict[str, torch.Tensor]:
    """State dict of the pickled module in a published GNM-style checkpoint ({"model": module, ...})."""
    obj = read_restricted(path)
    module = obj.get("model") if isinstance(obj, dict) else obj
    if not isinstance(module, _Stub):
        what = (f"a dict with keys {sorted(obj)[:4]}{' ...' if len(obj) > 4 else ''}" if isinstance(obj, dict)
                else type(obj).__name__)
        raise CheckpointError(f"{path}: expected a pickled module under 'model', found {what}; "
                              "is this the right --kind?")
    state = stub_state_dict(module)
    if state and all(k.startswith("module.") for k in state):  # saved wrapped in nn.DataParallel
        state = {k[len("module."):]: v for k, v in state.items()}
    if not state:
        raise CheckpointError(f"{path}: the pickled module {module._stub_name} holds no parameters")
    return state


# ------------------------------------------------------------------------------ import
def _shape(state: dict, key: str, path: Path) -> tuple[int, ...]:
    if key not in state:
        raise CheckpointError(f"{path}: no {key!r} in the state dict; is this the right --kind?")
    return tuple(state[key].shape)


def _weights_only_reason(err: Exception) -> str:
    """What torch's weights_only unpickler refused, without its advice to unpickle fully."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    for line in lines:
        if "WeightsUnpickler error:" in line:
            return line.split("WeightsUnpickler error:", 1)[1].strip().split(". ")[0].rstrip(".")
    plain = [line for line in lines if "weights_only" not in line and "torch.load" not in line]
    return (plain[-1] if plain else type(err).__name__)[:300].rstrip(".")


def _load_state_dict_file(path: Path) -> Any:
    """`torch.load(weights_only=True)` of a published state dict, every failure one message naming the file."""
    from arforcing.models.checkpoint import _check_torch_container

    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file does not exist")
    _check_torch_container(path)  # random bytes, text, a cut zip: said so by their first bytes
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{path}: refused by torch.load(weights_only=True) ({_weights_only_reason(err)}). A published NoMaD "
            "checkpoint is a plain state dict of tensors; this file holds other Python objects, which are "
            "never unpickled here (unpickling can run code from the file)") from None
    except (RuntimeError, EOFError, ValueError, zipfile.BadZipFile, KeyError) as err:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({_weights_only_reason(err)}); it may be "
                              "truncated or damaged") from None


def published_state(path: str | Path, kind: str) -> tuple[dict[str, torch.Tensor], PolicyConfig]:
    """State dict and matching published-size config of a GNM (`gnm_large.pth`) or NoMaD (`nomad.pth`) file.

    Context length, prediction length and encoding size are read from the tensors' shapes; the
    rest is the published architecture."""
    path = Path(path)
    if path.is_file():
        verify_weights(path, unrecorded=False)  # a hub-cache download is checked against its blob digest
    if kind == "gnm":
        state = read_pickled_module(path)
        k = _shape(state, "obs_mobilenet.0.0.weight", path)[1] // 3 - 1
        out, _ = _shape(state, "action_predictor.0.weight", path)
        enc = _shape(state, "compress_observation.0.weight", path)[0]
        goal = _shape(state, "compress_goal.2.weight", path)[0]
        config = get_policy_config("gnm", context_size=k, len_traj_pred=out // 4, obs_encoding_size=enc,
                                   goal_encoding_size=goal)
    elif kind == "nomad":
        state = _load_state_dict_file(path)
        if isinstance(state, dict) and isinstance(state.get("model"), dict):
            state = state["model"]
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: expected a state dict, found {type(state).__name__}")
        _, n, e = _shape(state, "vision_encoder.positional_encoding.pos_enc", path)
        config = get_policy_config("nomad", context_size=n - 2, encoding_size=e)
    else:
        raise ValueError(f"policy kind {kind!r}: expected gnm or nomad")
    return state, config


def import_policy(path: str | Path, kind: str, out: str | Path) -> tuple[Path, PolicyConfig, int]:
    """Load a published checkpoint strictly into our architecture and write it as a policy directory."""
    state, config = published_state(path, kind)
    model = build_policy(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: does not match the published {kind} architecture: {err}") from err
    save_policy(out, model, config, metadata={"imported_from": str(path), "kind": kind})
    return Path(out), config, sum(p.numel() for p in model.parameters())
