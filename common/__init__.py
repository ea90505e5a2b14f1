"""Shared core of the SCDMPC fleet: vehicle model, scenario, coupling graph, messages, codec, config."""
