"""The grasp domain shared by every process: grasp vectors, quaternions, table planes, the
gripper's dimensions and the objects. It imports nothing of the other packages, and no web,
database, torch or MuJoCo code."""
