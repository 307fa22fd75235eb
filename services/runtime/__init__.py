"""What every service stands on: the Zenoh bus, typed publish/subscribe, heartbeats and the run loop."""
