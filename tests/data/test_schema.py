import numpy as np
import pytest

from lightning_canon.data import schema


def make_group(V=3, H=24, W=20, P=50, with_gt=True, seed=0):
    rng = np.random.default_rng(seed)
    meta = schema.SequenceMeta(
        sequence_id="seq7",
        category="car",
        num_views=V,
        image_size=(H, W),
        frame_index=list(range(0, 3 * V, 3)),
        num_frames=3 * V,
    )
    gt = (
        schema.GroundTruth(
            R_cam_obj=np.tile(np.eye(3), (V, 1, 1)).tolist(),
            R_seq_obj=np.eye(3).tolist(),
            symmetry=1,
        )
        if with_gt
        else None
    )
    return schema.SequenceGroup(
        key="seq7_0",
        meta=meta,
        rgb=np.broadcast_to(
            np.linspace(0, 255, W, dtype=np.uint8)[None, None, :, None], (V, H, W, 3)
        ).copy(),
        mask=(rng.random((V, H, W)) > 0.5).astype(np.uint8) * 255,
        valid=np.full((V, H, W), 255, np.uint8),
        K=np.tile(np.eye(3, dtype=np.float32), (V, 1, 1)),
        R_cam_seq=np.tile(np.eye(3, dtype=np.float32), (V, 1, 1)),
        t_cam_seq=rng.normal(size=(V, 3)).astype(np.float32),
        points=rng.normal(size=(P, 3)).astype(np.float32),
        ground_truth=gt,
    )


def test_round_trip_without_and_with_ground_truth():
    g = make_group()
    enc = schema.encode_sample(g)
    dec = schema.decode_sample(enc)
    assert dec.ground_truth is None
    np.testing.assert_array_equal(dec.mask, g.mask)
    np.testing.assert_array_equal(dec.t_cam_seq, g.t_cam_seq)
    assert np.abs(dec.rgb.astype(int) - g.rgb.astype(int)).max() <= 8  # JPEG, smooth image
    assert dec.meta == g.meta
    assert schema.decode_sample(enc, with_ground_truth=True).ground_truth == g.ground_truth


def test_pickle_member_refused():
    enc = schema.encode_sample(make_group())
    enc["extra.pickle"] = b"\x80\x04K\x01."
    with pytest.raises(schema.UnsafeShardError, match="pickle"):
        schema.decode_sample(enc)


def test_validate_names_field():
    g = make_group()
    g.K = g.K[:, :2]
    with pytest.raises(ValueError, match="K must be"):
        g.validate()
