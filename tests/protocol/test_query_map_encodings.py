"""``magicmap query map``: a grey occupancy PNG by default, channels on request, and replies
that carry their real Zenoh encodings."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import zenoh

from agent.mapbuilder.builder import GlobalMap
from agent.mapbuilder.builder.outputs import decode_png
from agent.runtime.queries import map_encoding, map_reply
from protocol.submap import UNKNOWN
from tests.support.transport_helpers import close_all, start_fleet


def gmap() -> GlobalMap:
    r = np.full((20, 30), UNKNOWN, dtype=np.uint8)
    r[5:10, 5:25] = 0      # free
    r[12, 5:25] = 255      # a wall
    return GlobalMap(r=r, g=r // 2, b=r // 3, origin=(0.0, 0.0), resolution=0.1)


def test_default_png_is_grey_occupancy_people_read() -> None:
    m = gmap()
    img = decode_png(map_reply(m, {}))
    assert img.ndim == 2  # one grey channel, north up
    north_up = img[::-1]
    assert (north_up[5:10, 5:25] == 255).all()   # free white
    assert (north_up[12, 5:25] == 0).all()       # occupied black
    assert (north_up[0, :] == 127).all()         # unknown mid-grey
    rgb = decode_png(map_reply(m, {"channel": "rgb"}))
    assert rgb.shape == (20, 30, 3)
    np.testing.assert_array_equal(rgb[::-1][..., 0], m.r)
    with pytest.raises(ValueError, match="grey is a picture"):
        map_reply(m, {"format": "raw", "channel": "grey"})


def test_encodings_by_format() -> None:
    assert map_encoding({}) == "image/png"
    assert map_encoding({"format": "raw"}) == "application/msgpack"
    with pytest.raises(ValueError, match="format must be"):
        map_encoding({"format": "gif"})


def test_query_replies_carry_their_encoding() -> None:
    """A queryable whose handler names an encoding answers with it over a real session; one
    that names none answers plain bytes, as before."""
    async def main() -> tuple[str, str]:
        (t,) = await start_fleet(["a"])
        try:
            async def png(key, params):
                return [(key, map_reply(gmap(), params), map_encoding(params))]

            async def plain(key, params):
                return [(key, b"x")]

            t.queryable(f"magicmap/{t.fleet}/agents/a/map", png)
            t.queryable(f"magicmap/{t.fleet}/agents/a/digest", plain)
            got = []
            for what in ("map", "digest"):
                replies = await asyncio.to_thread(
                    lambda w=what: list(t._session.get(f"magicmap/{t.fleet}/agents/a/{w}",
                                                       timeout=5.0)))
                got.append(str(replies[0].ok.encoding))
            return got[0], got[1]
        finally:
            await close_all([t])

    enc_map, enc_plain = asyncio.run(main())
    assert enc_map == str(zenoh.Encoding.IMAGE_PNG)
    assert enc_plain == str(zenoh.Encoding.ZENOH_BYTES)
