"""Board-state interpreter: arm-camera frames -> stable ``BoardObserved`` readings."""
