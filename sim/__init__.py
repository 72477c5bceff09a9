"""The digital twin: MuJoCo excavator, height-field soil, hydraulics, sensors, recording."""
