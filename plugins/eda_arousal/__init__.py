"""plugins.eda_arousal: SCR counting on the E4's EDA stream (see ``handler.EdaArousal``)."""
