"""Configuration: the rover config, scenario files and their conversion to the drivers' specs."""
