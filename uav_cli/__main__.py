from uav_cli import app

app()
