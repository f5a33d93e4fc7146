"""What a window really allocates on the device against what the memory plan says
(quieten.shot.ring.device_bytes), for the tests that bound one by the other."""
from quieten.shot.inputs import load_frame
from quieten.shot.ring import device_bytes
from quieten.shot.window import Window


def allocated_and_planned(device, plan, settings, pattern, frames):
    """Run one window over ``frames`` (denoising frame 2) counting every device allocation;
    (bytes of the per-pixel buffers allocated, bytes planned). The few small constant
    buffers (slot tables, dummies) are not planned, so only buffers of a plane or more count."""
    sizes = []
    empty = device.empty

    def counted(nbytes):
        sizes.append(max(int(nbytes), 4))
        return empty(nbytes)
    device.empty = counted
    try:
        win = Window(device, plan)
        loaded = {g: load_frame(plan, settings, pattern, g) for g in frames}
        for g in loaded:
            win.insert(loaded[g], 1, loaded.get(g - 1))
        win.choose(list(loaded.values()))
        win.denoise(2)
    finally:
        del device.empty
    allocated = sum(n for n in sizes if n >= plan.height * plan.width)
    return allocated, device_bytes(plan)
