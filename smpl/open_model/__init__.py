"""The open SMPL-layout body model, built from the CC0 MakeHuman assets (see `build`)."""
