"""The ground-station side: links, vehicles, the mission loop, MQTT, MCAP logs (asyncio)."""
