"""The SAC actor, the shared observation builder and the onboard companion."""
