"""Parts that put the monitor into other tools' loops (donkeycar)."""
