"""Hand models: serial DH chains and the built-in paradigmatic hand."""

from jaxgrasp.hands._paradigmatic import paradigmatic, reference_contacts
from jaxgrasp.hands._serial import SerialHand, dh_transform

__all__ = ["SerialHand", "dh_transform", "paradigmatic", "reference_contacts"]
