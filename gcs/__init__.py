"""Ground station: the CLI client (``uav gcs``) and the Rerun telemetry viewer (``uav view``)."""
