"""The ground station: links, vehicle registry, formation law, manager, recorder, replay."""
