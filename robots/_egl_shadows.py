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
table (read with numpy, by the record layouts of <elf.h>), checks that it is the one-byte object
it should be and that it holds true or false, and writes it in the loaded plugin (found with
``dlopen(RTLD_NOLOAD)`` and ``dlinfo``). The flag belongs to the loaded plugin, so it is set
after every load (:func:`robots.render.connect`). If the plugin build has no such symbol,
nothing is written, a warning says so, and the images keep their shadows.
"""

from __future__ import annotations

import ctypes
import functools
import os
import warnings

import numpy as np

_SYMBOL = "useShadowMap"
_RTLD_DI_LINKMAP = 2  # <dlfcn.h>: dlinfo request for the object's struct link_map


class _LinkMap(ctypes.Structure):
    # The leading fields of glibc's struct link_map (<link.h>); only l_addr is read.
    _fields_ = [("l_addr", ctypes.c_size_t), ("l_name", ctypes.c_char_p)]


_ELF64_SYM = np.dtype(
    [
        ("name", "<u4"),
        ("info", "u1"),
        ("other", "u1"),
        ("shndx", "<u2"),
        ("value", "<u8"),
        ("size", "<u8"),
    ]
)
_ELF64_SHDR = np.dtype(
    [
        ("name", "<u4"),
        ("type", "<u4"),
        ("flags", "<u8"),
        ("addr", "<u8"),
        ("offset", "<u8"),
        ("size", "<u8"),
        ("link", "<u4"),
        ("info", "<u4"),
        ("addralign", "<u8"),
        ("entsize", "<u8"),
    ]
)
_SHT_SYMTAB = 2
_STT_OBJECT = 1


@functools.lru_cache(maxsize=4)
def _symbol_offset(plugin_path: str) -> int | None:
    """st_value of the plugin's one-byte data object ``useShadowMap``, or None if absent.

    Reads the static symbol table (``.symtab``, SHT_SYMTAB) of a 64-bit little-endian ELF file
    with the layouts of <elf.h>: the section headers at e_shoff, the symbols as Elf64_Sym
    records, their names in the string table the symbol table's sh_link names.
    """
    # The file's bytes, not a memory map: numpy arrays over an mmap hold it open, and closing it
    # raises BufferError while any survives. One did in a Dask worker, whose profiler keeps
    # references to the frames it samples (and so to _find_flag's arrays) after they return.
    with open(plugin_path, "rb") as handle:
        data = handle.read()
    try:
        return _find_flag(data)
    except ValueError:  # a table that runs past the end of the file: not an ELF we know
        return None


def _find_flag(data) -> int | None:
    if data[:4] != b"\x7fELF" or data[4:6] != b"\x02\x01":  # ELFCLASS64, ELFDATA2LSB
        return None
    e_shoff = int.from_bytes(data[0x28:0x30], "little")
    e_shentsize = int.from_bytes(data[0x3A:0x3C], "little")
    e_shnum = int.from_bytes(data[0x3C:0x3E], "little")
    if e_shentsize != _ELF64_SHDR.itemsize or e_shoff + e_shnum * e_shentsize > len(data):
        return None
    sections = np.frombuffer(data, _ELF64_SHDR, count=e_shnum, offset=e_shoff)
    wanted = _SYMBOL.encode() + b"\0"
    found = []
    for symtab in sections[sections["type"] == _SHT_SYMTAB]:
        strtab = sections[int(symtab["link"])]
        names = data[int(strtab["offset"]) : int(strtab["offset"] + strtab["size"])]
        count = int(symtab["size"]) // _ELF64_SYM.itemsize
        symbols = np.frombuffer(data, _ELF64_SYM, count=count, offset=int(symtab["offset"]))
        candidates = symbols[(symbols["size"] == 1) & ((symbols["info"] & 0xF) == _STT_OBJECT)]
        found += [
            int(sym["value"])
            for sym in candidates
            if names[int(sym["name"]) : int(sym["name"]) + len(wanted)] == wanted
        ]
    return found[0] if len(found) == 1 else None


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
