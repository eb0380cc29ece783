"""MQTT bridge: selected bus events out to a broker, whitelisted operator commands in."""
