"""Thin-part completion: a part whose DINO blurred into the table rejoins its object; the table, a neighbour that
looks like itself, and a thin thing lying apart do not."""

import numpy as np
import pytest

from grasping.proposals.antipodal import table_band
from grasping.thin_parts import TableAppearance, ThinPartCompletionConfig

TABLE_DINO, BODY_DINO, OTHER_DINO = np.array([0.0, 0.0]), np.array([4.0, 0.0]), np.array([0.0, 4.0])
GREY, DARK = np.array([0.6, 0.6, 0.6]), np.array([0.1, 0.08, 0.05])


def _grid(x0, x1, y0, y1, step=0.004):
    xs, ys = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def _scene(seed: int = 0):
    """Labelled parts of a small cloud: table, a box body, a dark strap lying off the box's side at 6 mm (its DINO
    nearly the table's, as a trained field renders a thin part), a box touching the body that looks like another
    object, and a dark cable lying 6 cm away."""
    rng = np.random.default_rng(seed)
    parts = {}

    def add(name, xy, z, dino, rgb, dino_noise=0.1):
        """A box's top at height ``z`` over the footprint ``xy`` and its side walls down to the table."""
        n = len(xy)
        pts = np.column_stack([xy, np.full(n, z)])
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        edge = xy[(np.isclose(xy, lo) | np.isclose(xy, hi)).any(axis=1)]
        walls = [np.column_stack([edge, np.full(len(edge), h)]) for h in np.arange(0.004, z, 0.004)]
        pts = np.concatenate([pts, *walls]) + rng.normal(0, 0.0005, (n + sum(map(len, walls)), 3))
        m = len(pts)
        parts[name] = (pts, np.tile(rgb, (m, 1)) + rng.normal(0, 0.01, (m, 3)), dino + rng.normal(0, dino_noise, (m, 2)))

    add("table", _grid(-0.15, 0.15, -0.15, 0.15, 0.006), 0.0, TABLE_DINO, GREY)
    body = _grid(-0.03, 0.03, -0.03, 0.03)
    add("body", body, 0.04, BODY_DINO, np.array([0.2, 0.3, 0.8]))
    strap = _grid(0.03, 0.10, -0.004, 0.004)
    add("strap", strap, 0.006, TABLE_DINO * 0.8 + BODY_DINO * 0.2, DARK)
    add("neighbour", _grid(-0.03, 0.03, 0.029, 0.07), 0.04, OTHER_DINO, np.array([0.8, 0.3, 0.2]))
    add("cable", _grid(-0.10, -0.04, -0.10, -0.09), 0.006, TABLE_DINO, DARK)
    names = np.concatenate([[k] * len(v[0]) for k, v in parts.items()])
    pts, rgb, dino = (np.concatenate([v[i] for v in parts.values()]) for i in range(3))
    table = TableAppearance(TABLE_DINO + rng.normal(0, 0.1, (2000, 2)), np.tile(GREY, (2000, 1)) + rng.normal(0, 0.01, (2000, 3)))
    return names, pts, np.clip(rgb, 0, 1), dino.astype(np.float32), table


def _complete(config=None, seed=0):
    names, pts, rgb, dino, table = _scene(seed)
    fill = names == "body"  # what the DINO fill keeps: what looks like the seed
    out = (config or ThinPartCompletionConfig()).setup().complete(pts, rgb, dino, fill, BODY_DINO, table, OTHER_DINO[None], 0.01)
    return names, fill, out


@pytest.mark.parametrize("seed", [0, 1])
def test_a_thin_part_blurred_into_the_table_rejoins_its_object(seed):
    names, fill, out = _complete(seed=seed)
    assert not fill[names == "strap"].any()
    assert out[names == "strap"].mean() > 0.95
    assert out[names == "body"].all()
    assert out[names == "table"].mean() < 0.01  # a table point beside the object beyond the table's own 99th percentile
    assert not out[names == "neighbour"].any(), "a touching object that looks like itself must not join"
    assert not out[names == "cable"].any(), "a thin thing not joined to the object must not join"


def test_a_detached_piece_joins_only_where_the_query_describes_it():
    """The cable 6 cm away is a piece nothing joins to the mask (a plug beyond a cable the views did not reconstruct):
    it joins when ``describes`` says the query describes it, and only the pieces it names are offered."""
    names, pts, rgb, dino, table = _scene()
    fill = names == "body"
    offered = []

    def describes(extra):
        offered.append(set(names[extra]))
        return extra[names[extra] == "cable"]

    out = ThinPartCompletionConfig().setup().complete(pts, rgb, dino, fill, BODY_DINO, table, OTHER_DINO[None], 0.01,
                                                      describes)
    assert out[names == "cable"].all() and out[names == "strap"].mean() > 0.95
    assert not out[names == "neighbour"].any()
    # offered: the candidates left apart (the cable, stray table points), never the neighbour that looks like itself
    assert "cable" in offered[0] and "neighbour" not in offered[0] and "strap" not in offered[0]
    refused = ThinPartCompletionConfig().setup().complete(pts, rgb, dino, fill, BODY_DINO, table, OTHER_DINO[None],
                                                          0.01, lambda extra: extra[:0])
    assert not refused[names == "cable"].any()


def test_a_touching_neighbour_the_field_blurred_into_the_object_joins_only_unless_claimed():
    """A trained field may render a touching neighbour's DINO like the seed's (a Kitchen NeRF's dust brush beside the
    dish scrub brush): the cloud links it to the mask, so it joins, unless ``unclaimed`` (offered exactly what the
    completion joined) says another object claims it. The strap stays either way."""
    names, pts, rgb, dino, table = _scene()
    dino[names == "neighbour"] = BODY_DINO + (dino[names == "neighbour"] - OTHER_DINO)
    fill = names == "body"
    complete = ThinPartCompletionConfig().setup().complete
    blurred = complete(pts, rgb, dino, fill, BODY_DINO, table, OTHER_DINO[None], 0.01)
    assert blurred[names == "neighbour"].mean() > 0.95 and blurred[names == "strap"].mean() > 0.95
    offered = []

    def unclaimed(joined):
        offered.append(joined)
        return joined[names[joined] != "neighbour"]

    out = complete(pts, rgb, dino, fill, BODY_DINO, table, OTHER_DINO[None], 0.01, unclaimed=unclaimed)
    assert not out[names == "neighbour"].any() and out[names == "strap"].mean() > 0.95 and out[fill].all()
    assert np.array_equal(np.sort(offered[0]), np.flatnonzero(blurred & ~fill))


def test_disabled_completion_returns_the_fill():
    names, fill, out = _complete(ThinPartCompletionConfig(enabled=False))
    assert np.array_equal(out, fill)


def test_an_empty_fill_stays_empty():
    names, pts, rgb, dino, table = _scene()
    out = ThinPartCompletionConfig().setup().complete(pts, rgb, dino, np.zeros(len(pts), bool), BODY_DINO, table,
                                                      OTHER_DINO[None], 0.01)
    assert not out.any()


def test_table_band_follows_the_tables_noise_within_its_bounds():
    rng = np.random.default_rng(0)
    assert table_band(rng.normal(0, 0.0001, 500), 0.003, 3.0, 0.008) == pytest.approx(0.003)
    assert table_band(rng.normal(0, 0.002, 5000), 0.003, 3.0, 0.008) == pytest.approx(0.006, rel=0.1)
    assert table_band(rng.normal(0, 0.01, 5000), 0.003, 3.0, 0.008) == pytest.approx(0.008)
    assert table_band(np.zeros(10), 0.003, 3.0, 0.008) == pytest.approx(0.003)  # too few to measure
