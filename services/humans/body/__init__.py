"""Body models behind one interface (interface.py): anny (default) and SMPL (user-supplied files)."""
