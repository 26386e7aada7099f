"""Hand models: serial chains (DH or joint axes), the paradigmatic hand, the arm of Fig. 1."""

from jaxgrasp.hands._arm import fig1_arm, fig1_grasp, fig1_object
from jaxgrasp.hands._close import Closure, close_on
from jaxgrasp.hands._paradigmatic import paradigmatic, reference_contacts
from jaxgrasp.hands._serial import (
    Finger,
    Hand,
    dh_transform,
    rpy_rotation,
    transform,
)

__all__ = [
    "Closure",
    "Finger",
    "Hand",
    "close_on",
    "dh_transform",
    "fig1_arm",
    "fig1_grasp",
    "fig1_object",
    "paradigmatic",
    "reference_contacts",
    "rpy_rotation",
    "transform",
]
