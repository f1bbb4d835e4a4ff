"""What a command pays before its first useful work: Taichi's compiling (issue 28).

Three things live here:

- :func:`cache_directory`: where Taichi's offline cache of compiled kernels lives.  One stable folder
  per user, ``$XDG_CACHE_HOME/tisim/taichi`` (``~/.cache/tisim/taichi``), unless
  ``TI_OFFLINE_CACHE_FILE_PATH`` names another.  Taichi's own default (``~/.cache/taichi/ticache``)
  is shared with every other Taichi program and worktree, and Taichi trims it to 100 MB by least
  recent use, so a warm second run could find its kernels evicted.  :func:`cache_settings` also raises
  the folder's cap to :data:`CACHE_MAX_BYTES` (1 GiB): Taichi's 100 MB holds about 200 of tisim's
  compiled kernels (0.47 MB each), fewer than the test suite and the main job make between them, and
  past the cap Taichi deletes the least recently used quarter when a process exits: the main job's
  margin, run after the benchmarks, compiled again for 52 s of its 58.
- :func:`speed_up_front_end`: Taichi 1.7's Python front end (the kernel's AST turned into Taichi's IR)
  runs in every process, the offline cache only skipping what comes after.  Much of that time
  re-reads and re-formats source text that does not change: each inlined ``@ti.func`` call reads its
  function's source again (``inspect.getsourcelines``, a ``textwrap.fill`` per line), and each AST node
  formats its position for error messages (a ``TextWrapper`` per node), and each ``@ti.func`` decoration
  asks ``inspect.getframeinfo`` whether it sits in a class body.  They are memoised here, per function
  (and the file's modification time), per node position and per line, and the class test reads its line
  from ``linecache`` directly: the same strings and answers, so the same IR, the same offline-cache key
  and the same machine code; error messages are unchanged.  About a third of
  the front end's time on the seed's chunk kernel.  ``TISIM_TAICHI_FRONT_END_CACHE=0`` leaves Taichi as
  it is (the benchmark's "before"); a Taichi without these internals is left alone.
- the compile clock (:func:`compile_seconds`): the seconds spent in the first call of each kernel
  signature through :class:`tisim.core.launch.Launcher` (Taichi's front end, its back end or the offline
  cache, and LLVM's machine code, made at a kernel's first launch), so that a run can report its compile
  time apart from its own (``compile_s`` and ``wall_s`` in summary.json).
"""

from __future__ import annotations

import ast
import linecache
import os
import sys
import textwrap
import time

try:  # Taichi 1.7's front end; another Taichi is left as it is
    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils
except ImportError:  # pragma: no cover - a Taichi without these modules
    kernel_impl = ast_transformer_utils = None

__all__ = ["cache_directory", "cache_settings", "CACHE_MAX_BYTES", "speed_up_front_end", "compile_seconds",
           "add_compile_seconds", "front_end_cached"]

#: the cap on tisim's offline cache folder (Taichi's default is 100 MB, for every folder)
CACHE_MAX_BYTES = 2**30

_compile_seconds = 0.0
_patched = False


def cache_directory() -> str:
    """Taichi's offline cache folder: ``TI_OFFLINE_CACHE_FILE_PATH`` if set, else ``$XDG_CACHE_HOME/tisim/taichi``
    (``XDG_CACHE_HOME`` defaulting to ``~/.cache``)."""
    named = os.environ.get("TI_OFFLINE_CACHE_FILE_PATH")
    if named:
        return named
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "tisim", "taichi")


def cache_settings() -> dict:
    """``ti.init``'s offline-cache arguments: tisim's folder (:func:`cache_directory`) and its cap
    (:data:`CACHE_MAX_BYTES`), each only where the environment does not choose it
    (``TI_OFFLINE_CACHE_FILE_PATH``, ``TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES``, which Taichi reads itself); a
    folder the user named keeps Taichi's cap unless that is set too."""
    if os.environ.get("TI_OFFLINE_CACHE_FILE_PATH"):
        return {}
    settings = {"offline_cache_file_path": cache_directory()}
    if not os.environ.get("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES"):
        settings["offline_cache_max_size_of_files"] = CACHE_MAX_BYTES
    return settings


def compile_seconds() -> float:
    """Seconds spent so far in this process in kernels' first calls (their compiling); a run takes the difference."""
    return _compile_seconds


def add_compile_seconds(seconds: float) -> None:
    global _compile_seconds
    _compile_seconds += seconds


def front_end_cached() -> bool:
    """Whether :func:`speed_up_front_end` is in effect."""
    return _patched


def speed_up_front_end() -> bool:
    """Memoise the source reading and position formatting of Taichi 1.7's front end (see the module's
    docstring); returns whether it is in effect.  Idempotent."""
    global _patched, _original_pos_info
    if _patched:
        return True
    if os.environ.get("TISIM_TAICHI_FRONT_END_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    needed = ("_get_tree_and_ctx", "getsourcefile", "getsourcelines", "_get_global_vars", "ASTTransformerContext",
              "_inside_class", "_KERNEL_CLASS_STACKFRAME_STMT_RES")
    if kernel_impl is None or not all(hasattr(kernel_impl, name) for name in needed) or not hasattr(
            getattr(ast_transformer_utils, "ASTTransformerContext", None), "get_pos_info") or not hasattr(
            ast_transformer_utils, "TextWrapper"):
        return False  # another Taichi: its front end as it is
    _original_pos_info = ast_transformer_utils.ASTTransformerContext.get_pos_info
    kernel_impl._get_tree_and_ctx = _get_tree_and_ctx
    kernel_impl._inside_class = _inside_class
    ast_transformer_utils.ASTTransformerContext.get_pos_info = _get_pos_info
    ast_transformer_utils.TextWrapper = _MemoWrapper
    _patched = True
    return True


_sources: dict = {}  # function -> (its file's mtime, file, source lines, start line, dedented text)
_positions: dict = {}  # a node's position -> Taichi's message for it
_original_pos_info = None


def _source(func):
    entry = _sources.get(func)
    file = entry[1] if entry else kernel_impl.getsourcefile(func)
    try:
        stamp = os.stat(file).st_mtime_ns if file else None
    except OSError:
        stamp = None
    if entry is None or entry[0] != stamp or stamp is None:
        src, start = kernel_impl.getsourcelines(func)
        src = [textwrap.fill(line, tabsize=4, width=9999) for line in src]  # as Taichi does
        entry = _sources[func] = (stamp, file, src, start, textwrap.dedent("\n".join(src)))
    return entry


def _get_tree_and_ctx(self, excluded_parameters=(), is_kernel=True, arg_features=None, args=None, ast_builder=None,
                      is_real_function=False):
    # Taichi 1.7.4's _get_tree_and_ctx with the source read once per function (the tree is parsed afresh:
    # the transformer writes into it)
    _, file, src, start_lineno, text = _source(self.func)
    tree = ast.parse(text)
    tree.body[0].decorator_list = []
    variables = kernel_impl._get_global_vars(self.func)
    if is_kernel or is_real_function:
        for i in self.template_slot_locations:  # template parameters into the globals
            variables[self.arguments[i].name] = args[i]
    return tree, kernel_impl.ASTTransformerContext(
        excluded_parameters=excluded_parameters, is_kernel=is_kernel, func=self, arg_features=arg_features,
        global_vars=variables, argument_data=args, src=list(src), start_lineno=start_lineno, file=file,
        ast_builder=ast_builder, is_real_function=is_real_function)


def _get_pos_info(self, node):
    body = getattr(node, "body", None)
    key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent, type(node).__name__, node.lineno,
           node.end_lineno, node.col_offset, node.end_col_offset,
           body[0].lineno if isinstance(body, list) and body else None, len(self.src))
    message = _positions.get(key)
    if message is None:
        message = _positions[key] = _original_pos_info(self, node)
    return message


class _MemoWrapper(textwrap.TextWrapper):
    """get_pos_info's ``TextWrapper(width=80)``: a line wraps the same every time."""

    _lines: dict = {}

    def wrap(self, text):
        key = (self.width, text)
        lines = self._lines.get(key)
        if lines is None:
            lines = self._lines[key] = tuple(super().wrap(text))
        return list(lines)


def _inside_class(level_of_class_stackframe):
    """Taichi's test at each ``@ti.func`` / ``@ti.kernel`` decoration (is it in a class body?) reads the
    decorating frame's line through ``inspect.getframeinfo``, which scans sys.modules for the frame's
    module; the line itself, from linecache, is the same."""
    try:
        frame = sys._getframe(level_of_class_stackframe)
        first = linecache.getline(frame.f_code.co_filename, frame.f_lineno).strip()
        return any(pattern.match(first) for pattern in kernel_impl._KERNEL_CLASS_STACKFRAME_STMT_RES)
    except Exception:  # as Taichi's: any failure means "not in a class"
        return False


def timed_first_call(call, *args):
    """``call(*args)``, its duration added to the compile clock."""
    start = time.perf_counter()
    try:
        return call(*args)
    finally:
        add_compile_seconds(time.perf_counter() - start)
