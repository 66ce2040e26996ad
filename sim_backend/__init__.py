"""The emulator: the rover's drives on CAN over pybullet physics, and its benchmark."""
