"""plugins.lsl_outlet: emobot's streams as Lab Streaming Layer outlets (handler.LslOutlets)."""
