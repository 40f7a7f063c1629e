"""One file per model family; ``plan_for(model)`` picks the first adapter that recognises the model.

A family maintained elsewhere registers its own adapter — any object with ``matches(model) -> bool`` and
``plan(model) -> ModelPlan`` — and is asked before the built-in ones::

    >>> from torch import nn
    >>> from maskattn.masking.adapters import ModelPlan, Site, register, unregister, plan_for
    >>> class MyNet(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.mixer = nn.Linear(8, 8)   # attention written by hand, in a module of any name
    >>> class MyNetAdapter:
    ...     @staticmethod
    ...     def matches(model): return isinstance(model, MyNet)
    ...     @staticmethod
    ...     def plan(model): return ModelPlan("mynet", [Site("mixer", model.mixer, "auto")])
    >>> register(MyNetAdapter)
    >>> plan_for(MyNet()).adapter
    'mynet'
    >>> unregister(MyNetAdapter)
"""

from __future__ import annotations

from maskattn.masking.adapters import (croco, cut3r, da3, fast3r, generic, hf, learned, mapanything, pi3, spann3r, standin,
                                       streamvggt, timm, uniception, vggt)
from maskattn.masking.adapters.base import ModelPlan, Site

# Most specific first; generic last.
ADAPTERS = [standin, learned, mapanything, da3, vggt, pi3, spann3r, cut3r, croco, fast3r, streamvggt, uniception, timm, hf, generic]

"""The built-in adapters (modules with ``matches`` and ``plan``), in the order ``plan_for`` asks them, after the
registered ones: most specific first, ``generic`` (attention found by behaviour) last."""


_REGISTERED: list = []


def register(adapter) -> None:
    """Ask ``adapter`` (``matches(model)``, ``plan(model) -> ModelPlan``) before every built-in adapter.

    Example::

        >>> from torch import nn
        >>> class LinearAdapter:                       # claims every nn.Linear, its one site the model itself
        ...     matches = staticmethod(lambda model: isinstance(model, nn.Linear))
        ...     plan = staticmethod(lambda model: ModelPlan("linear", [Site("", model, "auto")]))
        >>> register(LinearAdapter); plan_for(nn.Linear(2, 2)).adapter
        'linear'
        >>> unregister(LinearAdapter); plan_for(nn.Linear(2, 2)).adapter
        'generic'
        >>> register(object())
        Traceback (most recent call last):
        ...
        maskattn.errors.MaskAttnError: an adapter with matches(model) and plan(model) -> ModelPlan; got <object object at ...>. Fix: ...
    """
    if not callable(getattr(adapter, "matches", None)) or not callable(getattr(adapter, "plan", None)):
        from maskattn.errors import MaskAttnError
        raise MaskAttnError("an adapter with matches(model) and plan(model) -> ModelPlan",
                            got=f"{adapter!r}", fix="see maskattn.masking.adapters.generic for the shape of one")
    if adapter not in _REGISTERED:
        _REGISTERED.insert(0, adapter)


def unregister(adapter) -> None:
    """Stop asking ``adapter`` (one ``register`` added; any other is ignored).

    Example::

        >>> from torch import nn
        >>> class Mine:
        ...     matches = staticmethod(lambda model: True)
        ...     plan = staticmethod(lambda model: ModelPlan("mine", []))
        >>> register(Mine); plan_for(nn.Identity()).adapter
        'mine'
        >>> unregister(Mine); unregister(Mine)          # a second time, or one never registered: nothing happens
        >>> plan_for(nn.Identity()).adapter
        'generic'
    """
    if adapter in _REGISTERED:
        _REGISTERED.remove(adapter)


def plan_for(model) -> ModelPlan:
    """The ``ModelPlan`` (attention sites, patch size, layouts, heads) of the first adapter that recognises ``model``:
    the registered ones, newest first, then ``ADAPTERS``.

    Example::

        >>> from torch import nn
        >>> from maskattn.testing import TinyReconstructor
        >>> plan = plan_for(TinyReconstructor(seed=0))
        >>> plan.adapter, plan.patch_size, [(s.name, s.role) for s in plan.sites][:3]
        ('standin', 14, [('frame_blocks.0.attn', 'frame'), ('frame_blocks.1.attn', 'frame'), ('global_blocks.0.attn', 'global')])
        >>> class Net(nn.Module):                        # a family no adapter knows: found by behaviour and type
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.attn = nn.MultiheadAttention(8, 2, batch_first=True)
        >>> plan = plan_for(Net()); plan.adapter, [(s.name, s.door, s.found) for s in plan.sites]
        ('generic', [('attn', 'key_padding_mask', 'type')])
    """
    for adapter in _REGISTERED + ADAPTERS:
        if adapter.matches(model):
            return adapter.plan(model)
    raise AssertionError("generic adapter matches everything")


__all__ = ["plan_for", "register", "unregister", "ModelPlan", "Site", "ADAPTERS"]
