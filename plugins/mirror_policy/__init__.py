"""An example policy plugin: naive emotion mirroring (the rule the paper argues against)."""
