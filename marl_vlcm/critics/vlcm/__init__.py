"""The MA-VLCM: dataset format and clip loader (``episodes``, ``dataset``: numpy, torch, webdataset only),
backbones (``backbones``: transformers), the model (``model``: torch-geometric, peft), its losses, trainer,
checkpoints, and the MAPPO critic (``critic``). Import submodules directly; nothing heavy loads here."""
