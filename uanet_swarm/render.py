"""Drawing the swarm with pygame, in the colours of the paper's Fig. 1.

Everything is drawn onto an off-screen ``pygame.Surface``; only ``human=True`` opens a
window. What a frame shows (bottom layer first):

* a faint heat overlay of the FNC field of the first live agent (``show_field``): orange
  where that agent, standing there now, would give a higher FNC than where it is, the
  more so the higher (``World.relay_field``); clear elsewhere;
* airports (purple diamonds) and obstacles (black cells, drawn over an airport);
* links: a thin line between every two linked nodes, coloured by connected component
  (the largest component steel blue, the others from :data:`COMPONENT_COLOURS`);
* each agent's start cell (green, a little larger than a cell so that it still shows when
  the target is the same cell), its target cell (red) and its path (a black line);
* nodes: blue discs with a ring in their component's colour (grey: isolated); a small
  badge counts nodes sharing a cell. Agents are larger blue discs with a white and a
  black ring; a crashed agent is a grey disc with a red cross;
* a header with step, FNC (a bar, with the threshold marked) and outcome; a legend below.

The target (red) of a live agent is the cell where it would give the highest FNC now
(``World.relay_field``), the one nearest to the agent (fewest moves, then straight-line
distance) among ties; once the episode has ended in success it is the cell where the
agent ended (in continuous mode, where success means "at the threshold once", only if the
swarm is at the threshold at the end). A crashed agent has no target. The replayed nodes
keep moving, so a running agent's target moves with them.
"""

from __future__ import annotations

import os
import sys
import warnings
from typing import TYPE_CHECKING

import numpy as np

from uanet_swarm.config import EnvConfig
from uanet_swarm.connectivity import adjacency
from uanet_swarm.core import FNC_EPS, OUTCOMES, as_bool, as_int, is_int, reaches_threshold

if TYPE_CHECKING:
    from uanet_swarm.connectivity import LinkModel
    from uanet_swarm.scenario import Episode
    from uanet_swarm.world import World

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (after the variable that silences its banner)

# --- colours (RGB): the paper's Fig. 1 first, then our additions ----------------------------
NODE = (30, 90, 220)  # UAV nodes: blue (Fig. 1)
OBSTACLE = (0, 0, 0)  # obstacles: black (Fig. 1)
START = (40, 170, 75)  # the agent's start: green (Fig. 1)
TARGET = (225, 40, 40)  # the agent's target: red (Fig. 1)
PATH = (20, 20, 20)  # the agent's path: a black line (Fig. 1), a hair off OBSTACLE
BACKGROUND = (250, 250, 246)
GRID_LINE = (232, 232, 226)
AIRPORT = (135, 75, 190)
AIRPORT_FILL = (236, 226, 246)
LARGEST_COMPONENT = (70, 130, 180)  # links and rings of the largest component
COMPONENT_COLOURS = (  # the other components, by decreasing size (no orange: FIELD_HEAT's)
    (200, 50, 160),
    (20, 160, 150),
    (150, 110, 40),
    (120, 90, 220),
    (110, 160, 30),
    (230, 90, 110),
)
ISOLATED = (160, 160, 160)  # ring of a node alone in its component
AGENT_RING = (255, 255, 255)
AGENT_OUTLINE = (20, 20, 20)  # near-black, so only obstacles are pure black
CRASHED = (150, 150, 150)
CRASH_MARK = (225, 40, 40)
BADGE = (255, 255, 255)
BADGE_TEXT = (20, 20, 20)
FIELD_HEAT = (255, 165, 0)  # hue of the FNC-field overlay
FIELD_MAX_ALPHA = 110  # the overlay stays faint: at most this opacity (of 255)
HEADER_BG = (33, 39, 48)
HEADER_TEXT = (238, 238, 238)
HEADER_DIM = (160, 168, 178)
BAR_BG = (70, 78, 90)
BAR_FILL = (90, 170, 240)
BAR_THRESHOLD = (255, 255, 255)
LEGEND_BG = (240, 240, 234)
LEGEND_TEXT = (50, 50, 50)
OUTCOME_COLOURS = {
    "running": (200, 200, 200),
    "success": (90, 210, 110),
    "crash": (255, 95, 95),
    "timeout": (255, 185, 70),
}

TARGET_FRAME_PX = 576  # the grid's side in pixels is about this (32 cells x 18 px)
MAX_MAP_PX = 8192  # the largest map side a given cell_px may make (about 200 MB a frame)
HEADER_PX = 44
LEGEND_PX = 24

# Antialiased discs where pygame-ce has them (2.5+), plain ones before.
_disc = getattr(pygame.draw, "aacircle", pygame.draw.circle)

_set_dummy_driver = False  # True when this module set SDL_VIDEODRIVER=dummy itself
#: ``human`` renderers with a window open: pygame has one display per process, which they
#: share (each draws its frame into it); the last one to close shuts it.
_open_windows = 0


def _outside_level() -> int:
    """``stacklevel`` that makes a warning from its caller point at the first frame outside
    this package (the user's ``env.reset()`` or ``env.render()``)."""
    package, frame, level = os.path.dirname(__file__), sys._getframe(1), 1
    while frame.f_back is not None and frame.f_code.co_filename.startswith(package):
        frame, level = frame.f_back, level + 1
    return level


def _use_dummy_driver() -> None:
    """Headless drawing: SDL's dummy video driver, unless the user chose a driver."""
    global _set_dummy_driver
    if "SDL_VIDEODRIVER" not in os.environ:
        os.environ["SDL_VIDEODRIVER"] = "dummy"
        _set_dummy_driver = True


class Renderer:
    """Draws one world of a :class:`~uanet_swarm.world.World` as an RGB frame.

    Args:
        config: the environment's config (grid size, agents, threshold).
        human: also show each frame in a pygame window, at ``fps`` frames per second.
        fps: frame rate of the window (human mode).
        show_field: draw the FNC-field heat overlay.
        cell_px: pixels per cell, an int >= 2 with ``grid_size * cell_px <= MAX_MAP_PX``;
            None (the default) for ``TARGET_FRAME_PX / grid_size``, rounded (at least 2).

    Bad arguments raise a ``ValueError`` naming them.
    """

    def __init__(self, config: EnvConfig, human: bool = False, fps: int = 4,
                 show_field: bool = True, cell_px: int | None = None):
        human, show_field = as_bool("human", human), as_bool("show_field", show_field)
        fps = as_int("fps", fps, 1)
        g = config.grid_size
        if cell_px is None:
            cell = max(2, round(TARGET_FRAME_PX / g))
        else:
            cell = as_int("cell_px", cell_px, 2)
            if g * cell > MAX_MAP_PX:
                raise ValueError(f"cell_px must be <= {MAX_MAP_PX // g} for a {g}x{g} grid "
                                 f"(a map of at most {MAX_MAP_PX} px a side), got {cell_px!r}")
        self.config = config
        self.human = human
        self.fps = fps
        self.show_field = show_field
        self.cell = cell
        side = self.cell * g
        # Even sizes, so the frames encode as yuv420p video without rescaling.
        self.width = side + side % 2
        self.height = HEADER_PX + side + LEGEND_PX + (HEADER_PX + side + LEGEND_PX) % 2
        self.grid_top = HEADER_PX
        if not self.human:
            _use_dummy_driver()
        pygame.font.init()
        self.font = pygame.font.Font(None, 22)
        self.small = pygame.font.Font(None, 17)
        self._shows: tuple[bool, bool, bool, int] | None = None  # the header's layout
        self.tiny = pygame.font.Font(None, max(10, self.cell * 2 // 3))
        self.surface = pygame.Surface((self.width, self.height))
        self.window: pygame.Surface | None = None
        self.clock: pygame.time.Clock | None = None

    # --- geometry -----------------------------------------------------------------------
    def centre(self, cell: np.ndarray) -> tuple[int, int]:
        """Pixel (x, y) of the centre of grid cell ``(row, col)``."""
        return (int(cell[1]) * self.cell + self.cell // 2,
                self.grid_top + int(cell[0]) * self.cell + self.cell // 2)

    def cell_rect(self, cell: np.ndarray, inset: int = 0) -> pygame.Rect:
        return pygame.Rect(int(cell[1]) * self.cell + inset,
                           self.grid_top + int(cell[0]) * self.cell + inset,
                           self.cell - 2 * inset, self.cell - 2 * inset)

    # --- frame --------------------------------------------------------------------------
    def draw(self, world: World, b: int = 0, episode: Episode | None = None,
             caption: str | None = None) -> np.ndarray:
        """Draw world ``b``; return the frame as uint8 ``(height, width, 3)``.

        ``episode`` (default ``world.episodes[b]``) gives the airports and the seed;
        ``caption`` is an extra line in the header (e.g. the policy's name). ``b`` out of
        ``range(world.batch_size)`` is a ``ValueError`` naming it.
        """
        if not is_int(b) or not 0 <= b < world.batch_size:
            raise ValueError(f"b must be an int in range({world.batch_size}) (the world's "
                             f"batch size), got {b!r}")
        b = int(b)
        episode = world.episodes[b] if episode is None else episode
        s = self.surface
        s.fill(BACKGROUND)
        k = self.config.n_agents
        alive = world.alive[b]
        if self.show_field and alive.any():
            first = int(np.argmax(alive))
            self._draw_field(world.relay_field(first)[b], world.obstacles[b],
                             world.agent_pos[b, first])
        self._draw_grid()
        for cell in np.asarray(episode.mobility.airports):
            self._draw_airport(cell)
        for cell in np.argwhere(world.obstacles[b]):
            pygame.draw.rect(s, OBSTACLE, self.cell_rect(cell))

        positions = world.node_positions()[b]
        active = world.active[b]
        colours = component_colours(world.labels[b], active)
        self._draw_links(world.links, positions, active, colours)

        for i in range(k):
            path = world.agent_path[b, :world.t + 1, i]
            # One size larger than the target, so both show when they share a cell.
            pygame.draw.rect(s, START, self.cell_rect(path[0], -2), border_radius=4)
            target = agent_target(world, b, i)
            if target is not None:
                pygame.draw.rect(s, TARGET, self.cell_rect(target), border_radius=2)
        for i in range(k):
            path = world.agent_path[b, :world.t + 1, i]
            if len(path) > 1:
                pygame.draw.lines(s, PATH, False, [self.centre(p) for p in path],
                                  max(2, self.cell // 6))

        self._draw_nodes(positions[k:], colours[k:])
        for i in range(k):
            self._draw_agent(positions[i], bool(alive[i]))
        self._draw_header(world, b, episode, caption)
        self._draw_legend()

        frame = np.frombuffer(pygame.image.tobytes(s, "RGB"), np.uint8)
        frame = frame.reshape(self.height, self.width, 3).copy()
        if self.human:
            self._show()
        return frame

    def _draw_field(self, field: np.ndarray, obstacles: np.ndarray, here: np.ndarray) -> None:
        now, best = float(field[tuple(here)]), float(field[~obstacles].max(initial=0.0))
        if best - now < 1e-12:  # no cell would do better than where the agent is
            return
        level = np.clip((field - now) / (best - now), 0.0, 1.0)
        alpha = np.where(obstacles, 0, level ** 2 * FIELD_MAX_ALPHA).astype(np.uint8)
        g = field.shape[0]
        rgba = np.empty((g, g, 4), np.uint8)
        rgba[..., :3] = FIELD_HEAT
        rgba[..., 3] = alpha
        small = pygame.image.frombuffer(rgba.tobytes(), (g, g), "RGBA")
        self.surface.blit(pygame.transform.scale(small, (g * self.cell, g * self.cell)),
                          (0, self.grid_top))

    def _draw_grid(self) -> None:
        g, c = self.config.grid_size, self.cell
        bottom = self.grid_top + g * c
        for j in range(g + 1):
            pygame.draw.line(self.surface, GRID_LINE, (j * c, self.grid_top), (j * c, bottom))
            pygame.draw.line(self.surface, GRID_LINE, (0, self.grid_top + j * c),
                             (g * c, self.grid_top + j * c))

    def _draw_airport(self, cell: np.ndarray) -> None:
        x, y = self.centre(cell)
        h = self.cell // 2
        diamond = [(x, y - h), (x + h, y), (x, y + h), (x - h, y)]
        pygame.draw.polygon(self.surface, AIRPORT_FILL, diamond)
        pygame.draw.polygon(self.surface, AIRPORT, diamond, 2)

    def _draw_links(self, links: LinkModel, positions: np.ndarray, active: np.ndarray,
                    colours: list[tuple[int, int, int]]) -> None:
        pos = positions.astype(np.int32)
        linked = adjacency(pos[None], links, active[None])[0]  # the simulator's own links
        layer = pygame.Surface((self.width, self.height), pygame.SRCALPHA)
        for i, j in zip(*np.nonzero(np.triu(linked, 1))):
            pygame.draw.aaline(layer, (*colours[i], 150), self.centre(pos[i]),
                               self.centre(pos[j]))
        self.surface.blit(layer, (0, 0))

    def _draw_nodes(self, positions: np.ndarray, colours: list) -> None:
        r = max(2, round(self.cell * 0.3))
        cells, first, counts = np.unique(positions, axis=0, return_index=True,
                                         return_counts=True)
        for cell, i, count in zip(cells, first, counts):
            x, y = self.centre(cell)
            _disc(self.surface, colours[i], (x, y), r + 2)
            _disc(self.surface, NODE, (x, y), r)
            if count > 1:
                self._badge(cell, str(count))

    def _badge(self, cell: np.ndarray, text: str) -> None:
        rect = self.cell_rect(cell)
        label = self.tiny.render(text, True, BADGE_TEXT)
        w, h = label.get_size()
        box = pygame.Rect(rect.right - w - 1, rect.top - 3, w + 2, h)
        pygame.draw.rect(self.surface, BADGE, box, border_radius=3)
        self.surface.blit(label, (box.x + 1, box.y))

    def _draw_agent(self, cell: np.ndarray, alive: bool) -> None:
        x, y = self.centre(cell)
        r = max(4, self.cell // 2)  # the cell's corners keep its start/target colour
        if not alive:
            _disc(self.surface, CRASHED, (x, y), r - 1)
            d = r - 3
            for sign in (-1, 1):
                pygame.draw.line(self.surface, CRASH_MARK, (x - d, y - sign * d),
                                 (x + d, y + sign * d), 3)
            return
        _disc(self.surface, AGENT_OUTLINE, (x, y), r)
        _disc(self.surface, AGENT_RING, (x, y), r - 2)
        _disc(self.surface, NODE, (x, y), r - 4)

    def _draw_header(self, world: World, b: int, episode: Episode,
                     caption: str | None) -> None:
        s, cfg = self.surface, self.config
        pygame.draw.rect(s, HEADER_BG, (0, 0, self.width, HEADER_PX))
        fnc = float(world.fnc[b])
        outcome = str(world.outcome()[b])
        show_step, show_fnc, show_outcome, bar_w = self._header_shows()
        x = 10
        for text, shown in ((f"step {world.own_step[b]}/{cfg.max_steps}", show_step),
                            (f"FNC {fnc:.3f}", show_fnc)):
            if shown:
                label = self.font.render(text, True, HEADER_TEXT)
                s.blit(label, (x, 6))
                x += label.get_width() + 14
        if show_outcome:
            label = self.font.render(outcome, True, OUTCOME_COLOURS.get(outcome, HEADER_TEXT))
            s.blit(label, (self.width - label.get_width() - 10, 6))
        if bar_w:  # a narrow frame (small cells) leaves the bar out, not the text
            bar = pygame.Rect(x, 9, bar_w, 10)
            pygame.draw.rect(s, BAR_BG, bar, border_radius=3)
            pygame.draw.rect(s, BAR_FILL, (bar.x, bar.y, round(bar.w * fnc), bar.h),
                             border_radius=3)
            tx = bar.x + round(bar.w * cfg.threshold)
            pygame.draw.line(s, BAR_THRESHOLD, (tx, bar.y - 3), (tx, bar.bottom + 2), 2)
        details = [f"seed {episode.seed} ({cfg.split})", f"{cfg.n_nodes} nodes",
                   f"range {world.links.max_range:g}", f"threshold {cfg.threshold:g}"]
        if caption:
            details.insert(0, caption)
        line = self.small.render("  \u00b7  ".join(details), True, HEADER_DIM)
        while line.get_width() > self.width - 20 and len(details) > 1:
            details.pop()  # whole items only
            line = self.small.render("  \u00b7  ".join(details), True, HEADER_DIM)
        s.blit(line, (10, 27))

    def _header_shows(self) -> tuple[bool, bool, bool, int]:
        """Which of step, FNC and outcome the header's first line shows, and the FNC bar's
        width (0: none): decided once per renderer from the labels' widest texts
        (:func:`header_layout`), so nothing comes, goes or changes size between the
        frames of a video."""
        if self._shows is None:
            m = self.config.max_steps
            widest = [max(self.font.size(t)[0] for t in texts) for texts in (
                [f"step {m}/{m}"] + [f"step {d * len(str(m))}/{m}" for d in "0123456789"],
                [f"FNC {d}.{d}{d}{d}" for d in "0123456789"], OUTCOMES)]
            self._shows = header_layout(self.width, *widest)
        return self._shows

    def _draw_legend(self) -> None:
        s = self.surface
        top = self.height - LEGEND_PX
        pygame.draw.rect(s, LEGEND_BG, (0, top, self.width, LEGEND_PX))
        y = top + LEGEND_PX // 2
        x = 8
        r = 5
        items = ("node", "agent", "start", "target", "path", "obstacle", "airport", "link") + \
            (("FNC gain",) if self.show_field else ())
        for name in items:
            label = self.small.render(name, True, LEGEND_TEXT)
            if x + 2 * r + 5 + label.get_width() > self.width - 4:
                break  # a small frame shows the items that fit, none cut
            if name == "node":
                pygame.draw.circle(s, NODE, (x + r, y), r)
            elif name == "agent":
                pygame.draw.circle(s, AGENT_OUTLINE, (x + r, y), r + 1)
                pygame.draw.circle(s, AGENT_RING, (x + r, y), r)
                pygame.draw.circle(s, NODE, (x + r, y), r - 2)
            elif name in ("start", "target", "obstacle"):
                colour = {"start": START, "target": TARGET, "obstacle": OBSTACLE}[name]
                pygame.draw.rect(s, colour, (x, y - r, 2 * r, 2 * r), border_radius=2)
            elif name == "airport":
                diamond = [(x + r, y - r - 1), (x + 2 * r + 1, y), (x + r, y + r + 1), (x - 1, y)]
                pygame.draw.polygon(s, AIRPORT_FILL, diamond)
                pygame.draw.polygon(s, AIRPORT, diamond, 2)
            elif name == "path":
                pygame.draw.line(s, PATH, (x, y), (x + 2 * r, y), 3)
            elif name == "link":
                pygame.draw.aaline(s, LARGEST_COMPONENT, (x, y + r), (x + 2 * r, y - r))
            else:  # the heat overlay at its strongest, over the map's background
                a = FIELD_MAX_ALPHA / 255
                heat = tuple(round(a * h + (1 - a) * b) for h, b in zip(FIELD_HEAT, BACKGROUND))
                pygame.draw.rect(s, heat, (x, y - r, 2 * r, 2 * r))
            s.blit(label, (x + 2 * r + 5, y - label.get_height() // 2))
            x += 2 * r + 5 + label.get_width() + 10

    # --- window -------------------------------------------------------------------------
    def _show(self) -> None:
        if self.window is None or self.clock is None:
            self.window, self.clock = self._open_window()
        pygame.event.pump()
        window = pygame.display.get_surface()  # shared: another renderer may have resized it
        if window is None or window.get_size() != (self.width, self.height):
            window = pygame.display.set_mode((self.width, self.height))
        self.window = window
        window.blit(self.surface, (0, 0))
        pygame.display.flip()
        self.clock.tick(self.fps)

    def _open_window(self) -> tuple[pygame.Surface, pygame.time.Clock]:
        """Open the display (off-screen when there is none), or join the one another
        ``human`` renderer has open: the window and its clock."""
        global _set_dummy_driver, _open_windows
        shared = pygame.display.get_surface() if pygame.display.get_init() else None
        if _open_windows and shared is not None:
            _open_windows += 1
            return shared, pygame.time.Clock()
        if _set_dummy_driver:  # an earlier headless renderer chose it, not the user
            del os.environ["SDL_VIDEODRIVER"]
            _set_dummy_driver = False
            pygame.display.quit()
        try:
            pygame.display.init()
            window = pygame.display.set_mode((self.width, self.height))
        except pygame.error as err:
            warnings.warn(f"no display for render_mode='human' ({err}); drawing off-screen",
                          stacklevel=_outside_level())
            pygame.display.quit()
            chosen = os.environ.get("SDL_VIDEODRIVER")  # a driver the user set failed too
            os.environ["SDL_VIDEODRIVER"] = "dummy"
            try:
                pygame.display.init()
                window = pygame.display.set_mode((self.width, self.height))
            finally:
                if chosen is None:
                    _set_dummy_driver = True
                else:  # SDL read it at init: give the user's choice back for later windows
                    os.environ["SDL_VIDEODRIVER"] = chosen
        pygame.display.set_caption("uanet-swarm")
        _open_windows += 1
        return window, pygame.time.Clock()

    def close(self) -> None:
        global _open_windows
        if self.window is not None:
            self.window = None
            _open_windows = max(_open_windows - 1, 0)
            if not _open_windows:  # the last window of the process
                pygame.display.quit()


def component_colours(labels: np.ndarray, active: np.ndarray) -> list[tuple[int, int, int]]:
    """Colour per node: its component's, by decreasing size; isolated and inactive grey."""
    sizes: dict[int, int] = {}
    for label in labels[active]:
        sizes[int(label)] = sizes.get(int(label), 0) + 1
    ranked = sorted((label for label, size in sizes.items() if size > 1),
                    key=lambda label: (-sizes[label], label))
    colour_of = {label: (LARGEST_COMPONENT if rank == 0 else
                         COMPONENT_COLOURS[(rank - 1) % len(COMPONENT_COLOURS)])
                 for rank, label in enumerate(ranked)}
    return [colour_of.get(int(label), ISOLATED) if on else ISOLATED
            for label, on in zip(labels, active)]


def agent_target(world: World, b: int, agent: int) -> np.ndarray | None:
    """The red cell of ``agent`` in world ``b`` (see the module docstring), or None."""
    if not world.alive[b, agent]:
        return None
    here = world.agent_pos[b, agent].astype(np.int64)
    connected = reaches_threshold(float(world.fnc[b]), world.config.threshold)
    if world.done[b] and world.success[b] and (connected or not world.config.continuous):
        return here
    field = np.where(world.obstacles[b], -np.inf, world.relay_field(agent)[b])
    best = np.argwhere(field >= field.max() - FNC_EPS)
    steps = np.abs(best - here).max(axis=1)
    dist2 = ((best - here) ** 2).sum(axis=1)
    return best[np.lexsort((dist2, steps))[0]]


def header_layout(width: int, step: int, fnc: int, outcome: int
                  ) -> tuple[bool, bool, bool, int]:
    """The header's first line in a frame ``width`` px wide, from its labels' widest
    texts' widths: whether it shows the step, FNC and outcome labels, and the FNC bar's
    width (0: none). Step and FNC go from the left (10 px margin, 14 px apart), the
    outcome right-aligned (10 px margin, at least 8 px after FNC: 6 and a margin for
    kerning). What does not fit is left out whole: first the step label, then the
    outcome, then FNC, and the bar with it. The bar follows the left labels, 14 px before
    the outcome, at most 120 px and only where 20 fit."""
    for show_step, show_outcome in ((True, True), (False, True), (False, False)):
        left = 10 + (step + 14 if show_step else 0) + fnc
        right = width - 10 - (outcome if show_outcome else 0)
        if left + (8 if show_outcome else 0) <= right:
            room = right - (14 if show_outcome else 0) - (left + 14)
            return show_step, True, show_outcome, min(120, room) if room >= 20 else 0
    return False, False, False, 0
