"""One shot, along the data path: ``plan`` (what the shot needs), ``cameras`` (motion estimated
from each frame's camera where none was rendered), ``inputs`` (a frame read and
placed on the canvas), ``ring`` (the device frame ring and the memory/band arithmetic),
``window`` (the one window loop: ring + stages), ``job`` (which frames, the farm contract's
file rules), ``outputs`` (the steps after stage 4 and the writer) and ``run`` (ShotDenoiser,
``denoise``). Each module imports only those before it in this list."""
