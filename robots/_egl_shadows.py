"""The EGL plugin's shadow-map pass, switched off: it cost most of a frame and drew artefacts.

PyBullet's EGL renderer (``eglRenderer``, its ``GLInstancingRenderer``) draws every image in two
passes: the whole scene from the light into a shadow map, then the camera's view, darkened where
the shadow map says the light is blocked. Measured on the Fig. 2 scene (one obstacle before the
wall, 640 x 420 at supersample 2, Mesa llvmpipe, process time per ``getCameraImage``): 27 ms with
the shadow pass and 10 ms without it; an 8 x 8 image, 16 ms against 0.7 ms. The pass costs the
same whatever is in view, so it was most of every frame. What it added to the images: a band
one or two samples wide along the obstacles' edges, darkened and cut into dashes by the shadow
map's sampling (up to 17 grey levels, on 0.8 % of the 640 x 420 samples of the Fig. 2 view), and
a lag: its shadows appear only from the third image after the pass starts. That lag is why the
first two images of every client used to differ from all later images of the same view. The
paper's scenes need none of it.

No PyBullet call reaches the switch: ``getCameraImage(shadow=0)`` and
``configureDebugVisualizer(COV_ENABLE_SHADOWS, 0)`` leave the plugin's images and times
unchanged (measured), because the pass is governed by a file-level ``static bool useShadowMap``
of the renderer compiled into the plugin, initialised to true and read by every
``renderScene()``. :func:`set_shadow_map` finds that variable through the plugin's ELF symbol
table (``pyelftools``), checks that it is the one-byte object it should be and that it holds
true or false, and writes it in the loaded plugin (found with ``dlopen(RTLD_NOLOAD)`` and
``dlinfo``). The flag belongs to the loaded plugin, so it is set after every load
(:func:`robots.render.connect`). If the plugin build has no such symbol, nothing is written, a
warning says so, and the images keep their shadows.
"""

from __future__ import annotations

import ctypes
import functools
import os
import warnings

_SYMBOL = "useShadowMap"
_RTLD_DI_LINKMAP = 2  # <dlfcn.h>: dlinfo request for the object's struct link_map


class _LinkMap(ctypes.Structure):
    # The leading fields of glibc's struct link_map (<link.h>); only l_addr is read.
    _fields_ = [("l_addr", ctypes.c_size_t), ("l_name", ctypes.c_char_p)]


@functools.lru_cache(maxsize=4)
def _symbol_offset(plugin_path: str) -> int | None:
    """st_value of the plugin's one-byte data object ``useShadowMap``, or None if absent."""
    try:
        from elftools.elf.elffile import ELFFile
    except ImportError:  # pragma: no cover - pyelftools is a dependency
        return None
    with open(plugin_path, "rb") as handle:
        elf = ELFFile(handle)
        symtab = elf.get_section_by_name(".symtab")
        if symtab is None:
            return None
        found = symtab.get_symbol_by_name(_SYMBOL) or []
        objects = [s for s in found if s["st_info"]["type"] == "STT_OBJECT" and s["st_size"] == 1]
        if len(objects) != 1:
            return None
        return int(objects[0]["st_value"])


def _flag(plugin_path: str) -> ctypes.c_uint8 | None:
    offset = _symbol_offset(plugin_path)
    if offset is None:
        return None
    try:
        # The plugin as PyBullet loaded it; RTLD_NOLOAD never loads a second copy.
        library = ctypes.CDLL(plugin_path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        libc = ctypes.CDLL(None)
        link_map = ctypes.POINTER(_LinkMap)()
        if libc.dlinfo(ctypes.c_void_p(library._handle), _RTLD_DI_LINKMAP, ctypes.byref(link_map)):
            return None
    except (OSError, AttributeError):
        return None
    return ctypes.c_uint8.from_address(link_map.contents.l_addr + offset)


def set_shadow_map(plugin_path: str, enabled: bool) -> bool:
    """Turn the loaded EGL plugin's shadow-map pass on or off; True if the flag was written.

    plugin_path: the plugin file PyBullet loaded (``importlib.util.find_spec("eglRenderer")``).
    Writes nothing and warns if the symbol is missing, the plugin is not loaded in this process,
    or the byte holds anything but 0 or 1 (then it is not the flag this module knows).
    """
    flag = _flag(str(plugin_path))
    if flag is None or flag.value not in (0, 1):
        warnings.warn(
            f"could not find the EGL renderer's {_SYMBOL} flag in {plugin_path}: its shadow-map "
            "pass stays on, so frames are slower and obstacles cast shadow-map shadows on the "
            "wall (images differ from the ones the results were made with)",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    flag.value = 1 if enabled else 0
    return True


def shadow_map_enabled(plugin_path: str) -> bool | None:
    """The loaded plugin's flag (None if it cannot be found)."""
    flag = _flag(str(plugin_path))
    return None if flag is None else bool(flag.value)
