"""A device audit that runs on the CPU: which operations of a step would mix the CPU and the GPU.

On a CPU-only machine every tensor is on the CPU, so a step that would fail on CUDA (a CPU tensor indexed
with indices on the GPU, a ``torch.cat`` of a CPU and a GPU tensor, a CPU generator drawing a GPU tensor,
``.numpy()`` of a GPU tensor) runs without complaint. :class:`DeviceAudit` follows, instead of the device,
where each tensor *would* live: it tags the tensors it is told are on the model's device (the parameters,
buffers and the batch: :meth:`DeviceAudit.on_device`) as ``device`` and follows every torch operation run
while it is active (a :class:`torch.overrides.TorchFunctionMode`):

- a factory (``torch.tensor``, ``zeros``, ``arange``, ``rand``, ``randperm``, ``from_numpy`` ...) without a
  ``device`` argument makes a ``host`` tensor (the CPU whatever the model's device), one with a device
  taken from a tagged tensor's ``.device`` (or the module's ``device``) a tensor with that tag;
  ``new_*`` / ``*_like`` inherit the source's tag;
- ``.cpu()``, ``.to("cpu")`` make ``host``; ``.cuda()``, ``.to(module.device)``, ``.to(t.device)`` or
  ``.to(t)`` for a ``device`` tensor ``t`` make ``device``; any other operation's result is ``device`` when
  one of its tensor inputs is, else ``host`` when one is;
- a move that on the CPU returns the tensor itself (``t.cpu()`` of a CPU tensor) returns a copy while
  the audit is on, as it does between a GPU and the CPU, so that each side keeps its own tag; and
  ``torch.from_numpy``, which torch function modes do not see, is wrapped while the audit is on;
- and it records a :class:`Finding` where an operation in the audited packages (``agplace`` by default;
  operations inside torch, Lightning and other libraries are followed but not reported) would fail on a
  GPU: inputs of both kinds (a 0-d ``host`` tensor beside ``device`` ones is allowed, as CUDA allows CPU
  scalars), except indexing a ``device`` tensor with ``host`` indices and ``copy_``, which CUDA accepts;
  a ``host`` tensor indexed with (or assigned) ``device`` tensors, and ``host`` values assigned into a
  ``device`` tensor through tensor indices; ``numpy()`` / ``__array__`` of a ``device`` tensor; a CPU
  ``torch.Generator`` drawing a ``device`` tensor.

What it cannot see: code that does not run in the audited call (other branches, other configs); the
backward pass (run by the autograd engine, outside the mode); operations inside C++ (a custom kernel's own
allocations); tensors created before the audit and not tagged (they count as neither: the audit stays
silent about them); device objects it cannot trace (``torch.device("cpu")`` typed out, or a device
rebuilt from a string: a factory given one makes an untagged tensor, a ``.to()`` to one keeps the
source's tag); and failures that are not about mixing devices (an op without a CUDA kernel, a dtype the
GPU does not support, non-determinism, memory). It flags what would raise; it does not prove a step runs
on a GPU. ``tests/test_device.py`` runs it over training steps, a validation and the miner's refreshes
(``_audit_fit``: the module's hooks wrapped so that each runs under the audit with its batch tagged).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch.overrides import TorchFunctionMode
from torch.utils.weak import WeakTensorKeyDictionary

__all__ = ["DeviceAudit", "Finding"]

HOST, DEVICE = "host", "device"
_TORCH_DIR = os.path.dirname(torch.__file__) + os.sep
_THIS_FILE = os.path.abspath(__file__)
_FACTORIES = {"tensor", "as_tensor", "asarray", "from_numpy", "zeros", "ones", "empty", "full", "arange", "range",
              "linspace", "logspace", "eye", "rand", "randn", "randint", "randperm", "normal", "tril_indices",
              "triu_indices", "scalar_tensor", "empty_strided", "frombuffer", "bartlett_window", "hann_window"}
_INHERITING = {"new_zeros", "new_ones", "new_empty", "new_full", "new_tensor", "zeros_like", "ones_like",
               "empty_like", "full_like", "rand_like", "randn_like", "randint_like"}
_INDEXING = {"__getitem__", "__setitem__", "index_put_", "index_put"}
_NO_MIXING_CHECK = {"copy_", "to", "cpu", "cuda", "numpy", "__array__", "tolist", "item", "__bool__", "__float__",
                    "__int__", "__index__", "__len__", "__iter__", "__repr__", "__format__", "__reduce_ex__",
                    "__deepcopy__"}


@dataclass
class Finding:
    """One operation that would fail on a GPU: what it was, where (file:line in the audited code), why."""

    op: str
    where: str
    why: str

    def __str__(self) -> str:
        return f"{self.where}: {self.op}: {self.why}"


def _tensors(obj) -> Iterable[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, (list, tuple)):
        for o in obj:
            yield from _tensors(o)
    elif isinstance(obj, dict):
        for o in obj.values():
            yield from _tensors(o)


def _name(func) -> str:
    name = getattr(func, "__name__", "")
    if name == "__get__":  # a property (Tensor.device, .shape, ...)
        owner = getattr(func, "__self__", None)
        return f"{getattr(owner, '__name__', '?')}.__get__"
    return name


class DeviceAudit(TorchFunctionMode):
    """``with DeviceAudit() as audit: audit.on_device(module, batch); step(...)``, then ``audit.findings``
    (a list of :class:`Finding`); the same audit may be entered again, its tags and findings carry over.

    Args:
        packages: the packages whose operations are reported (by the file of the innermost calling frame
            outside torch): package names or directories; default ``("agplace",)``.
    """

    def __init__(self, packages: Iterable[str] = ("agplace",)) -> None:
        super().__init__()
        self.findings: list[Finding] = []
        self.ops = 0  # operations followed
        self._tags = WeakTensorKeyDictionary()
        self._devices: dict[int, tuple[torch.device, str]] = {}  # id(device object) -> (it, tag), kept alive
        self._roots = tuple(self._root(p) for p in packages)
        self._from_numpy: list = []

    @staticmethod
    def _root(package: str) -> str:
        if os.sep in package:
            return os.path.abspath(package) + os.sep
        mod = sys.modules.get(package) or __import__(package)
        return os.path.dirname(os.path.abspath(mod.__file__)) + os.sep

    # ------------------------------------------------------------------------------------ tagging
    def on_device(self, *objs) -> None:
        """Tag as living on the model's device: tensors, containers of them, modules (their parameters
        and buffers, and the module's ``device`` object), objects with tensor attributes (a SparseTensor)."""
        for obj in objs:
            if isinstance(obj, torch.nn.Module):
                for t in list(obj.parameters()) + list(obj.buffers()):
                    self._tags[t] = DEVICE
                dev = getattr(obj, "_device", None)  # Lightning's module.device returns this very object
                if isinstance(dev, torch.device):
                    self._devices[id(dev)] = (dev, DEVICE)
            elif isinstance(obj, (torch.Tensor, list, tuple, dict)):
                for t in _tensors(obj):
                    self._tags[t] = DEVICE
            elif hasattr(obj, "__dict__"):
                self.on_device(*[v for v in vars(obj).values() if isinstance(v, (torch.Tensor, list, tuple, dict))])

    def tag(self, t: torch.Tensor) -> str | None:
        """``"host"``, ``"device"`` or None (not followed) for a tensor."""
        return self._tags.get(t)

    def _device_tag(self, dev) -> str | None:
        if dev is None:
            return None
        if isinstance(dev, str):
            return HOST if dev.split(":")[0] == "cpu" else DEVICE
        if isinstance(dev, int):
            return DEVICE  # a CUDA ordinal
        if isinstance(dev, torch.device):
            known = self._devices.get(id(dev))
            return known[1] if known is not None and known[0] is dev else None  # None: of unknown origin
        return None

    # ------------------------------------------------------------------------------------ the mode
    def __enter__(self):
        # torch.from_numpy is not seen by torch function modes: while the audit is on, its tensors are
        # tagged by a wrapper (a host tensor, whatever the model's device)
        original = torch.from_numpy

        def from_numpy(array):
            t = original(array)
            self._tags[t] = HOST
            return t

        self._from_numpy.append(original)
        torch.from_numpy = from_numpy
        return super().__enter__()

    def __exit__(self, *exc):
        torch.from_numpy = self._from_numpy.pop()
        return super().__exit__(*exc)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        self.ops += 1
        try:
            name = _name(func)
            if name in ("cpu", "cuda", "to") and args and out is args[0]:
                # on the CPU a move to the CPU returns the tensor itself; on a GPU machine a move between
                # the devices copies: copy here too, so that each of the two keeps its own tag
                moved = self._move_tag(name, args, kwargs)
                if moved is not None and moved != self._tags.get(out):
                    out = out.clone()
            self._follow(func, args, kwargs, out)
        except Exception as e:
            self.findings.append(Finding(_name(func), self._where() or "?", f"audit error: {e!r}"))
        return out

    def _where(self) -> str | None:
        """file:line of the innermost caller outside torch and this file, when it is in the packages."""
        frame = sys._getframe(1)
        while frame is not None:
            path = os.path.abspath(frame.f_code.co_filename)
            if not path.startswith(_TORCH_DIR) and path != _THIS_FILE:
                for root in self._roots:
                    if path.startswith(root):
                        rel = os.path.relpath(path, os.path.dirname(root.rstrip(os.sep)))
                        return f"{rel}:{frame.f_lineno} ({frame.f_code.co_name})"
                return None
            frame = frame.f_back
        return None

    def _report(self, name: str, why: str) -> None:
        where = self._where()
        if where is not None:
            self.findings.append(Finding(name, where, why))

    def _set(self, out, tag: str | None) -> None:
        if tag is None:
            return
        for t in _tensors(out):
            self._tags[t] = tag

    def _follow(self, func, args, kwargs, out) -> None:
        name = _name(func)
        if name == "device.__get__":  # remember which tensor a device object came from
            src = self._tags.get(args[0]) if args and isinstance(args[0], torch.Tensor) else None
            if src is not None and isinstance(out, torch.device):
                self._devices[id(out)] = (out, src)
            return
        if name.endswith("__get__"):
            return
        ins = list(_tensors(list(args) + list(kwargs.values())))
        tags = [self._tags.get(t) for t in ins]
        on_device = any(t == DEVICE for t in tags)
        gen = kwargs.get("generator")
        if isinstance(gen, torch.Generator) and gen.device.type == "cpu":
            target = self._device_tag(kwargs.get("device"))
            if target == DEVICE or on_device:
                self._report(name, "a CPU torch.Generator draws a tensor on the model's device (CUDA needs a "
                             "generator on the GPU, or draw on the CPU and move the result)")
        if name in _FACTORIES:
            if name in ("as_tensor", "asarray") and args and isinstance(args[0], torch.Tensor) \
                    and "device" not in kwargs:
                self._set(out, self._tags.get(args[0]))
            else:
                self._set(out, self._device_tag(kwargs["device"]) if "device" in kwargs else HOST)
            return
        if name in _INHERITING:
            self._set(out, self._device_tag(kwargs["device"]) if "device" in kwargs else
                      (self._tags.get(args[0]) if args and isinstance(args[0], torch.Tensor) else None))
            return
        if name in ("cpu", "cuda", "to"):
            self._set(out, self._move_tag(name, args, kwargs))
            return
        if name in ("numpy", "__array__"):
            if tags and tags[0] == DEVICE:
                self._report(name, "numpy() of a tensor on the model's device (CUDA tensors have no numpy view: "
                             "call .cpu() first)")
            return
        if name in _NO_MIXING_CHECK:  # copy_ copies across devices; the rest return no tensor
            return
        if name in _INDEXING and ins:
            if tags[0] == HOST and DEVICE in tags[1:]:
                self._report(name, "a CPU tensor indexed (or assigned into) with a tensor on the model's device")
            elif tags[0] == DEVICE and name == "__setitem__" and len(args) == 3 and any(
                    isinstance(k, torch.Tensor) for k in _tensors(args[1])) and isinstance(args[2], torch.Tensor) \
                    and self._tags.get(args[2]) == HOST and args[2].dim() > 0:
                self._report(name, "CPU values assigned into a tensor on the model's device through tensor indices")
        elif on_device and any(tag == HOST and t.dim() > 0 for t, tag in zip(ins, tags)):
            shapes = ", ".join(f"{tag}{list(t.shape)}" for t, tag in zip(ins, tags) if tag is not None)
            self._report(name, f"mixes tensors on the model's device with CPU tensors ({shapes})")
        self._set(out, DEVICE if on_device else (HOST if HOST in tags else None))

    def _move_tag(self, name: str, args, kwargs) -> str | None:
        """The tag of the result of ``t.cpu()``, ``t.cuda()`` or ``t.to(...)``: the target device's, else
        the source's (a dtype change, or a device object of unknown origin)."""
        if name == "cpu":
            return HOST
        if name == "cuda":
            return DEVICE
        src = self._tags.get(args[0]) if args and isinstance(args[0], torch.Tensor) else None
        target = kwargs.get("device")
        for a in args[1:]:
            if isinstance(a, torch.Tensor):
                return self._tags.get(a)
            if isinstance(a, (str, torch.device)) or (isinstance(a, int) and not isinstance(a, bool)):
                target = a
        if target is None:
            return src
        tag = self._device_tag(target)
        return tag if tag is not None else src
