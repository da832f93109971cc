"""One thin module per ``reconvla-ur5`` command: arguments in, the library called, an exit
code out. Nothing in the library imports from here."""
