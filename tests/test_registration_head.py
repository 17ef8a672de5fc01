"""The head apart from the shoulders: the head weight and the two rigid motions."""

from __future__ import annotations

import numpy as np

from conftest import DATA, need
from facecloud.config import Config
from facecloud.io import read
from facecloud.pipeline import prepare
from facecloud.registration import align
from facecloud.registration.head import HeadAndTorso, head_and_torso, head_weight
from facecloud.registration.motion import rotation_angle_deg
from facecloud.registration.result import RegistrationResult
from test_registration_acceptance import bust


def test_head_weight_is_one_on_the_face_zero_on_the_shoulders(rng):
    cloud, neck = bust(rng)
    w = head_weight(cloud)
    y = cloud.xyz[:, 1]
    assert w is not None and w.shape == (len(cloud),)
    assert np.all((w >= 0.0) & (w <= 1.0))
    assert np.all(w[y < 60.0] == 1.0)  # the face
    assert np.all(w[y > 250.0] == 0.0)  # the chest
    order = np.argsort(y)
    assert np.all(np.diff(w[order]) <= 1e-12)  # falls monotonically down the body
    ramp = (w > 0.0) & (w < 1.0)
    assert abs(np.median(y[ramp]) - neck) < 40.0  # the ramp sits on the neck


def test_head_weight_none_without_camera_or_shoulders(rng):
    cloud, _ = bust(rng)
    assert head_weight(cloud.replace(camera=None)) is None
    assert head_weight(cloud.select(np.flatnonzero(cloud.xyz[:, 1] < 150.0))) is None


def _result(T) -> RegistrationResult:
    return RegistrationResult(
        T_target_source=np.asarray(T, float),
        converged=True,
        iterations=1,
        fitness=1.0,
        inlier_rmse=0.0,
        correspondences=np.zeros((0, 2), np.intp),
        spacing=1.0,
    )


def test_starts_move_each_point_by_its_torso_share(rng):
    cloud, _ = bust(rng)
    w = head_weight(cloud)
    c, s = np.cos(0.3), np.sin(0.3)
    T_head = np.eye(4)
    T_head[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    T_head[:3, 3] = [5.0, -3.0, 2.0]
    T_torso = np.eye(4)
    T_torso[:3, 3] = [1.0, 2.0, 3.0]
    motion = HeadAndTorso(_result(T_head), _result(T_torso), w, w)
    src, tgt = motion.starts(cloud, cloud)
    D = np.linalg.inv(T_head) @ T_torso
    moved = cloud.xyz @ D[:3, :3].T + D[:3, 3]
    head, torso = w == 1.0, w == 0.0
    np.testing.assert_allclose(src.xyz[head], cloud.xyz[head])
    np.testing.assert_allclose(src.xyz[torso], moved[torso], atol=1e-9)
    Di = np.linalg.inv(D)
    np.testing.assert_allclose(tgt.xyz[torso], cloud.xyz[torso] @ Di[:3, :3].T + Di[:3, 3])
    mid = ~head & ~torso
    expect = cloud.xyz + (1.0 - w)[:, None] * (moved - cloud.xyz)
    np.testing.assert_allclose(src.xyz[mid], expect[mid], atol=1e-9)
    assert HeadAndTorso(_result(T_head)).starts(cloud, cloud) == (None, None)


def test_a_nod_with_the_shoulders_still():
    """07RI3W42UF nods up (~27 deg) with the shoulders in view: the whole cloud's one motion
    follows the shoulders; the head's finds the nod and the torso's stays near still."""
    d = need(DATA / "rap3df" / "subject_07RI3W42UF")
    cfg = Config()
    a, b = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "up")
    )
    whole = align(a, b, cfg.registration, rng=0)
    motion = head_and_torso(a, b, cfg.registration, rng=0)
    assert motion.articulated
    head = rotation_angle_deg(motion.head.T_target_source)
    torso = rotation_angle_deg(motion.torso.T_target_source)
    assert 20.0 < head < 35.0 and torso < 5.0
    assert rotation_angle_deg(whole.T_target_source) < 20.0
    assert motion.head.fitness > whole.fitness + 0.1


def test_a_half_turn_seen_from_the_front_with_head_turns():
    """3GXDQET turns ~46 deg (the colour face mesh's Kabsch fit) from front to 5QQ4PNS: the
    head's fit from its first two starts settles on the cheek (under 15 deg); with
    ``head_turns`` (the default) a head-turn start finds the turn, which the target's sensor
    sees better; without colour the head-turn starts are not tried."""
    import dataclasses

    from facecloud.registration.result import seen_fitness

    d = need(DATA / "rap3df" / "subject_3GXDQET")
    cfg = Config()
    a, b = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "5QQ4PNS")
    )
    turns = cfg.registration
    assert turns.head_turns  # the default
    plain = head_and_torso(a, b, dataclasses.replace(turns, head_turns=False), rng=0).head
    motion = head_and_torso(a, b, turns, rng=0)
    assert rotation_angle_deg(plain.T_target_source) < 15.0
    assert 35.0 < rotation_angle_deg(motion.head.T_target_source) < 60.0
    head = a.select(np.flatnonzero(motion.source_weight >= 0.5))
    assert seen_fitness(motion.head, head, b, turns) > seen_fitness(plain, head, b, turns)
    no_colour = (a.replace(colors=None), b.replace(colors=None))
    again = head_and_torso(*no_colour, turns, rng=0).head
    assert rotation_angle_deg(again.T_target_source) < 15.0  # eq. 1's starts only


def test_a_head_that_fits_well_tries_no_head_turn_starts(monkeypatch):
    """1NDPQ4Y front -> 0Z4ARAV (a few deg): the head's fit is well above
    ``TURNS_BELOW_FITNESS``, so the six head-turn fine stages are not run."""
    import facecloud.registration.head as head_module

    d = need(DATA / "rap3df" / "subject_1NDPQ4Y")
    cfg = Config()
    a, b = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "0Z4ARAV")
    )
    called = []
    monkeypatch.setattr(head_module, "_turned", lambda *args: called.append(1) or args[3])
    motion = head_and_torso(a, b, cfg.registration, rng=0)
    assert motion.head.fitness >= head_module.TURNS_BELOW_FITNESS
    assert not called
    monkeypatch.setattr(head_module, "TURNS_BELOW_FITNESS", 1.01)  # every fit: tried
    head_and_torso(a, b, cfg.registration, rng=0)
    assert called


def test_colour_distance_judges_the_session(rng):
    from facecloud.cloud import PointCloud
    from facecloud.config import RegistrationConfig
    from facecloud.registration.result import colour_distance, colour_problem

    xyz = rng.normal(size=(2000, 3))
    skin = np.clip(rng.normal([0.8, 0.6, 0.5], 0.05, (2000, 3)), 0, 1)
    a = PointCloud(xyz, colors=skin)
    same = PointCloud(xyz[::-1], colors=np.clip(skin[::-1] + rng.normal(0, 0.01, skin.shape), 0, 1))
    other = PointCloud(xyz, colors=np.clip(skin * [0.5, 0.6, 1.2], 0, 1))  # other light, shirt
    cfg = RegistrationConfig()
    assert colour_distance(a.colors, a.colors) == 0.0
    assert colour_distance(a.colors, same.colors) < 0.1
    assert colour_distance(a.colors, other.colors) > 0.9
    assert np.isnan(colour_distance(a.colors, None))
    assert colour_problem(a, same, cfg) is None
    assert "max_colour_distance 0.24" in colour_problem(a, other, cfg)
    assert colour_problem(a, other.replace(colors=None), cfg) is None  # not judged
    assert colour_problem(a, other, RegistrationConfig(max_colour_distance=1.0)) is None
    # colour the sensor did not see counts as delivered (black), not as filled: a capture
    # whose black strips were filled with skin is judged as the raw capture is
    black = rng.random(2000) < 0.1
    raw = PointCloud(xyz, colors=np.where(black[:, None], 0.0, skin))
    filled = raw.replace(colors=skin).with_attributes(unseen_colour=black)
    strict = RegistrationConfig(max_colour_distance=0.05)  # the black strips' 10 % count
    assert colour_problem(filled, same, strict) == colour_problem(raw, same, strict) is not None
    assert colour_problem(raw.replace(colors=skin), same, strict) is None  # unmarked: not so


def test_two_people_refused_before_the_icp():
    """Two people's fronts whose rigid fit passes (bench_acceptance: 1NDPQ4Y -> 0SZZJUV, head
    fitness over 0.5) are refused on their colours; --force goes on with a warning."""
    import pytest

    from facecloud.errors import AlignmentError
    from facecloud.pipeline import global_motion

    root = DATA / "rap3df"
    cfg = Config()
    a, b = (
        prepare(
            read(need(root / f"subject_{s}" / "front_depth.png")), cfg, np.random.default_rng(0)
        )[0]
        for s in ("1NDPQ4Y", "0SZZJUV")
    )
    with pytest.raises(AlignmentError, match=r"different people or sessions.*max_colour_distance"):
        global_motion(a, b, cfg, np.random.default_rng(0))
    with pytest.warns(UserWarning, match="max_colour_distance"):
        global_motion(a, b, cfg, np.random.default_rng(0), force=True)


def _rigid(rotvec, t) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_segment_follows_the_torsos_rigid_path(rng):
    """Points whose increments are only the torso's relative motion D (torso share 1) travel
    along D(u), not the straight chord; share 0 stays linear; the ends are unchanged."""
    from facecloud.registration import interpolate_rigid
    from facecloud.segment import Articulation, Segment

    D = _rigid([0.0, 0.0, 0.6], [5.0, -2.0, 1.0])  # 34 deg
    x = rng.normal(0.0, 100.0, (50, 3))  # source rows
    y = rng.normal(0.0, 100.0, (40, 3))  # joined target rows (where they end)
    Di = np.linalg.inv(D)

    def move(M, p):
        return p @ M[:3, :3].T + M[:3, 3]

    xyz0 = np.vstack([x, move(Di, y)])
    d_xyz = np.vstack([move(D, x) - x, y - move(Di, y)])
    n0 = np.tile([0.0, 0.0, 1.0], (90, 1))
    share = np.ones(90)
    share[:10] = 0.0  # head points of the source: the chord
    seg = Segment(
        xyz0=xyz0,
        d_xyz=d_xyz,
        normals0=n0,
        d_normals=np.zeros_like(n0),
        colors0=None,
        d_colors=None,
        T_target_source=np.eye(4),
        n_source=50,
        weight=np.ones(90),
        articulation=Articulation(D, share),
    )
    plain = Segment(**{**seg.__dict__, "articulation": None})
    for u in (0.0, 1.0):
        np.testing.assert_allclose(seg.frame(u).xyz, plain.frame(u).xyz)
    u = 0.5
    Du = interpolate_rigid(D, u)
    got = seg.frame(u).xyz
    np.testing.assert_allclose(got[10:50], move(Du, x[10:]), atol=1e-9)
    np.testing.assert_allclose(got[50:], move(Du @ Di, y), atol=1e-9)
    np.testing.assert_allclose(got[:10], plain.frame(u).xyz[:10])
    chord = plain.frame(u).xyz[10:50]
    assert np.median(np.linalg.norm(chord - got[10:50], axis=1)) > 1.0  # mm: the chord lags


def test_an_articulated_morph_replays_from_its_folder(tmp_path):
    """07RI3W42UF front -> up: the segment carries the torso's motion; the morph folder's
    segments.npz gives the same frames back, and the viewer's pieces follow the path."""
    from facecloud.io import write_morph
    from facecloud.io.morph_folder import read_animation
    from facecloud.pipeline import animate
    from facecloud.render.viewer import ARTICULATED_PIECES, pieces_of_animation

    d = need(DATA / "rap3df" / "subject_07RI3W42UF")
    clouds = [read(d / f"{c}_depth.png") for c in ("front", "up")]
    anim = animate(clouds, rng=0)
    seg = anim.segments[0]
    assert seg.articulation is not None and seg.articulation.torso.shape == (len(seg.xyz0),)
    times = np.linspace(0.0, 1.0, 5)
    write_morph(anim, times, tmp_path / "m")
    back = read_animation(tmp_path / "m")
    for t in (0.25, 0.5):
        np.testing.assert_allclose(back.frame(t).xyz, anim.frame(t).xyz, atol=1e-6)
    pieces = pieces_of_animation(anim, np.linspace(0.0, 1.0, 30))
    assert len(pieces) == ARTICULATED_PIECES
    for t in (0.3, 0.55):
        p = next(p for p in pieces if p.t_lo <= t <= p.t_hi)
        err = np.linalg.norm(p.frame(t).xyz - anim.frame(t).xyz, axis=1)
        assert np.percentile(err, 99) < 0.2  # mm


def test_a_turned_head_is_fitted_on_its_face():
    """2XUNTVA turns ~44 deg from front to AAVZ0GL (the colour face mesh of the front:
    41 deg by Kabsch): over the whole head, hair and outline slide like a sphere and the fit
    stops at about half the turn; refined on the face (here the points within 70 mm of the
    nose tip) it finds the turn, from the source's face or fitted back from the target's."""
    from facecloud.preprocess.region import face_centre

    d = need(DATA / "rap3df" / "subject_2XUNTVA")
    cfg = Config()
    a, b = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "AAVZ0GL")
    )

    def face(c):
        return c.xyz[np.linalg.norm(c.xyz - face_centre(c), axis=1) < 70.0]

    plain = head_and_torso(a, b, cfg.registration, rng=0)
    ahead = head_and_torso(a, b, cfg.registration, rng=0, faces=(face(a), None))
    back = head_and_torso(a, b, cfg.registration, rng=0, faces=(None, face(b)))
    assert rotation_angle_deg(plain.T_target_source) < 30.0
    assert 38.0 < rotation_angle_deg(ahead.T_target_source) < 52.0
    between = ahead.T_target_source @ np.linalg.inv(back.T_target_source)
    assert rotation_angle_deg(between) < 2.0
    # the pose's fitness and correspondences are over the whole head
    head = np.flatnonzero(ahead.source_weight >= 0.5)
    assert len(ahead.head.correspondences) == round(ahead.head.fitness * len(head))
    # the fit the motion is judged on, and the torso, are the head's own fit's: unchanged;
    # the face, fitted better, may only raise the seen fitness judged
    assert ahead.judged is not None and ahead.evidence is ahead.judged
    np.testing.assert_array_equal(ahead.evidence.T_target_source, plain.T_target_source)
    assert ahead.seen >= plain.seen and plain.evidence is plain.head
    np.testing.assert_array_equal(ahead.torso.T_target_source, plain.torso.T_target_source)


def test_a_head_under_long_hair_is_judged_on_its_face():
    """6BPKZTY front -> MM7IM2P (a tilt and a smile, long curly hair that the Kinect
    measures in holes): over the head the seen fitness is under ``min_fitness`` and the
    morph was refused; over the face (here the points within 70 mm of the nose tip), at the
    pose refined on it, it is well above. Judged on the higher of the two, the pair passes;
    without the face the same fit is refused as before."""
    from facecloud.preprocess.region import face_centre
    from facecloud.registration.result import unreliable

    d = need(DATA / "rap3df" / "subject_6BPKZTY")
    cfg = Config()
    a, b = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "MM7IM2P")
    )
    face = a.xyz[np.linalg.norm(a.xyz - face_centre(a), axis=1) < 70.0]
    plain = head_and_torso(a, b, cfg.registration, rng=0)
    ahead = head_and_torso(a, b, cfg.registration, rng=0, faces=(face, None))
    assert plain.seen < cfg.registration.min_fitness <= 0.6 < ahead.seen
    assert unreliable(plain.evidence, cfg.registration, seen=plain.seen) is not None
    assert unreliable(ahead.evidence, cfg.registration, seen=ahead.seen) is None
    np.testing.assert_array_equal(ahead.evidence.T_target_source, plain.T_target_source)


def test_a_face_fit_that_turns_the_head_away_is_not_kept(rng, monkeypatch):
    """``_on_face`` replaces the head's pose only where the face fits better and the head's
    seen fitness keeps ``FACE_SEEN_SHARE`` of its own: a face fit that flips the head is
    dropped, and so is one from a pose the face already fits."""
    import dataclasses

    import facecloud.registration.head as head_module

    cloud, _ = bust(rng)
    c, s = np.cos(0.2), np.sin(0.2)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    moved = cloud.replace(xyz=cloud.xyz @ T[:3, :3].T)
    cfg = Config().registration
    w = head_weight(cloud)
    face = cloud.xyz[cloud.xyz[:, 1] < 60.0]
    from scipy.spatial import cKDTree

    from facecloud.registration.target import prepare_target

    fitted = align(cloud.select(np.flatnonzero(w >= 0.5)), moved, cfg, init=T, rng=0)
    assert fitted.fitness >= head_module.FACE_BELOW_FITNESS
    tops = None, prepare_target(moved.select(np.flatnonzero(w > 0.0)))
    rest = cfg, np.random.default_rng(0), (2.5, 2.5), cKDTree(moved.xyz)
    # a head that fits well is not refined, nor its face judged
    on_face = head_module._on_face((cloud, moved), (w, w), tops, (face, None), fitted, *rest)
    assert on_face[0] is fitted and on_face[1] is None
    off = np.eye(4)  # a pose 6 mm short, fitting as little as a head laid on a cheek does
    off[2, 3] = 6.0
    start = dataclasses.replace(fitted, T_target_source=T @ off, fitness=0.5)
    args = ((cloud, moved), (w, w), tops, (face, None), start, *rest)
    refined, face_seen = head_module._on_face(*args)
    assert refined is not start and face_seen > 0.9
    assert rotation_angle_deg(refined.T_target_source @ np.linalg.inv(T)) < 0.5
    assert np.linalg.norm(refined.T_target_source[:3, 3] - T[:3, 3]) < 0.5  # mm
    right = dataclasses.replace(fitted, fitness=0.5)  # the face fits it already: kept
    assert (
        head_module._on_face((cloud, moved), (w, w), tops, (face, None), right, *rest)[0] is right
    )
    from facecloud.registration.stages import Stages

    real_refine = Stages.refine
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])  # half a turn about the vertical

    def turned_away(self, T0, restarts):
        res = real_refine(self, T0, restarts)
        return dataclasses.replace(res, T_target_source=res.T_target_source @ flip)

    monkeypatch.setattr(Stages, "refine", turned_away)
    kept, face_seen = head_module._on_face(*args)
    assert kept is start and face_seen < 0.9  # the face at the start's pose, 6 mm short


def test_the_face_raises_the_judged_fitness_only_with_colour(rng):
    """``judged_fitness``: below ``min_fitness`` with colour on both scans, the higher of
    the head's seen fitness and the face's; without colour (no session to judge) the whole
    fit's fitness, face or not; at or above ``min_fitness`` the fitness itself."""
    import dataclasses

    from facecloud.registration.result import judged_fitness, seen_fitness

    cloud, _ = bust(rng)
    cfg = Config().registration
    fit = align(cloud, cloud, cfg, rng=0)
    off = fit.T_target_source.copy()
    off[2, 3] += 4.5  # mm: a pose short of the surface, fitting part of the head
    low = dataclasses.replace(fit, T_target_source=off, fitness=0.3)
    grey = cloud.replace(colors=np.full((len(cloud), 3), 0.5))
    seen = seen_fitness(low, grey, grey, cfg)
    assert 0.05 < seen < 0.9
    assert judged_fitness(low, grey, grey, cfg) == seen
    assert judged_fitness(low, grey, grey, cfg, face=seen - 0.05) == seen
    assert judged_fitness(low, grey, grey, cfg, face=0.95) == 0.95
    assert judged_fitness(low, cloud, cloud, cfg, face=0.95) is None
    assert judged_fitness(fit, grey, grey, cfg, face=0.1) is None


def test_a_head_refined_from_a_start_on_its_face_keeps_a_turn_icp_slides_away_from():
    """07RI3W42UF turned left -> turned right (~79 deg, the composition of both captures'
    motions from the front): searched, the head slides to about a fifth of the turn; refined
    from the composed pose on the face (``head_start``), it stays at the turn."""
    d = need(DATA / "rap3df" / "subject_07RI3W42UF")
    cfg = Config()
    front, left, right = (
        prepare(read(d / f"{c}_depth.png"), cfg, np.random.default_rng(0))[0]
        for c in ("front", "left", "right")
    )
    from facecloud.preprocess.region import face_centre

    def face(c):
        return c.xyz[np.linalg.norm(c.xyz - face_centre(c), axis=1) < 70.0]

    to_left, to_right = (
        head_and_torso(front, c, cfg.registration, rng=0, faces=(face(front), None))
        for c in (left, right)
    )
    composed = to_right.T_target_source @ np.linalg.inv(to_left.T_target_source)
    assert rotation_angle_deg(composed) > 70.0
    searched = head_and_torso(left, right, cfg.registration, rng=0, faces=(face(left), None))
    started = head_and_torso(
        left, right, cfg.registration, rng=0, faces=(face(left), None), head_start=composed
    )
    assert rotation_angle_deg(searched.T_target_source @ np.linalg.inv(composed)) > 40.0
    # (the composition carries both captures' own errors, a few degrees)
    assert rotation_angle_deg(started.T_target_source @ np.linalg.inv(composed)) < 12.0
    # judged on the head's own fit at that pose, over the whole head
    head = np.flatnonzero(started.source_weight >= 0.5)
    assert started.evidence is started.head
    assert len(started.head.correspondences) == round(started.head.fitness * len(head))
