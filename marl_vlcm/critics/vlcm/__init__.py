"""The MA-VLCM: its dataset format and clip loader (light: numpy, torch, webdataset) and, in later
modules, the vision-language critic model. Import submodules directly; nothing heavy loads here."""
