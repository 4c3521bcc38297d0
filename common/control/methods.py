"""The registry of control methods: every method's name, description and properties.

One record per method (:class:`Method`), in one tuple (:data:`REGISTRY`). Configuration
validation, the CLIs' ``--method`` choices, ``teleop-compare``'s default sets, the metrics'
passivity figure and the setup's model need all read these records, not method names.
This module imports nothing of the implementations, so the configuration sits below them.

A master-only method (its command uses the generic slave law and needs nothing from the
slave's side) is one module defining a :class:`~common.control.controllers.Controller`
subclass (its ``init``, ``step`` and ``describe``) plus one :class:`Method` line naming
that class in :data:`REGISTRY` (``docs/architecture.md``, "Add a method"). The built-in
methods (``implementation=""``) are the cases of ``Controller`` itself. A variant
(``variant_of``) is one line: a registered method run with some settings fixed
(``settings``, applied over the run's configuration when its controller is built).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from common.errors import UserError

# What the metrics report as the method's passivity figure (``passivity_min_j``).
PASSIVITY_NONE = ""
# The smaller of the master's and the slave's passivity observers (TDPA). [J]
PASSIVITY_OBSERVERS = "observers"
# The energy stored in the channel: what entered at the master minus what left at the
# slave (wave variables). [J]
PASSIVITY_CHANNEL = "channel"


@dataclass(frozen=True)
class Method:
    """One control method: what the rest of the project may know about it."""

    name: str  # as on the command line and in the configuration's ``run.method``
    description: str  # one line, for help texts and tables
    # the slave reports the environment's force and the master displays it (docs/force.md)
    reflects_force: bool = False
    # the master needs the slave's model (kinematics of the predicted handle)
    needs_slave_model: bool = False
    # the passivity figure the metrics report for it
    passivity: str = PASSIVITY_NONE
    # "module:Class" of a Controller subclass; "" for the cases of Controller itself
    implementation: str = ""
    # a variant: the registered method it runs, with ``settings`` fixed ("" for none)
    variant_of: str = ""
    # a variant's settings, ("section.key", "value") pairs, over the run's configuration
    settings: tuple[tuple[str, str], ...] = ()

    @property
    def runs(self) -> str:
        """The name of the implementation this method runs (a variant: its base's)."""
        return self.variant_of or self.name

    def controller_class(self) -> type | None:
        """The Controller subclass of an added method (None: a built-in one)."""
        if not self.implementation:
            return None
        module, _, cls = self.implementation.partition(":")
        return getattr(importlib.import_module(module), cls)


# fmt: off
REGISTRY: tuple[Method, ...] = (
    Method("smo", "PD on the sliding-mode predictor observer (the paper's law), slave follows"),
    Method("smo-dc", "smo with drift correction from the measured round trip"),
    Method("pd", "PD on the delayed feedback, no compensation (the baseline)"),
    Method("plike", "P-like with damping injection (Nuno et al. 2009)"),
    Method("cdob", "communication disturbance observer (Natori et al. 2004)"),
    Method("pf", "position-force: the slave's force displayed at the master",
           reflects_force=True),
    Method("wave", "wave variables with impedance matching", reflects_force=True,
           passivity=PASSIVITY_CHANNEL),
    Method("tdpa", "time-domain passivity approach, a PO/PC at each port",
           reflects_force=True, passivity=PASSIVITY_OBSERVERS),
    Method("smo-fr", "smo with force reflection from a model of the environment",
           reflects_force=True, needs_slave_model=True),
    # The SMO's sliding term as an ablation, and the plain predictor it extends: with
    # K = 0 the observer's correction eta decays at its own rate C and the prediction is
    # the nominal model driven by the commands, open loop (docs/method.md, "What the
    # sliding term buys"); smo-dc's echo-indexed correction on that model is a Smith
    # predictor.
    Method("smo-k0", "smo without its sliding term (smo.k_per_inertia = 0): an ablation",
           variant_of="smo", settings=(("smo.k_per_inertia", "0"),)),
    Method("smith", "Smith predictor: the nominal model with the echo-indexed correction",
           variant_of="smo-dc", settings=(("smo.k_per_inertia", "0"),)),
    # The paper's slave applies the torque with its DOB and nothing else; by default the
    # predictors' slave also follows the predicted state (pd.follow_omega_n_rad_s,
    # docs/method.md, "The slave follows the prediction").
    Method("smo-paper", "smo with the paper's slave: torque and DOB, no follower PD",
           variant_of="smo", settings=(("pd.follow_omega_n_rad_s", "0"),)),
)
# fmt: on

#: The method a run uses unless told otherwise: the paper's.
DEFAULT_METHOD = REGISTRY[0].name


def method_names() -> tuple[str, ...]:
    """Every registered method's name, in registry order."""
    return tuple(m.name for m in REGISTRY)


def force_methods() -> tuple[str, ...]:
    """The force-reflecting methods (docs/force.md)."""
    return tuple(m.name for m in REGISTRY if m.reflects_force)


def lookup(name: str | None) -> Method | None:
    """The record of method ``name``; None if none has that name (e.g. an old log's)."""
    return next((m for m in REGISTRY if m.name == name), None)


def method(name: str) -> Method:
    """The record of method ``name``.

    Raises:
        UserError: no method of that name.
    """
    found = lookup(name)
    if found is None:
        raise UserError(f"unknown method '{name}' (choose from {', '.join(method_names())})")
    return found


def shows_force(environment: str, name: str | None) -> bool:
    """Whether a run has forces to report: an object to touch, or a force-reflecting method."""
    found = lookup(name)
    return environment != "free" or (found is not None and found.reflects_force)
