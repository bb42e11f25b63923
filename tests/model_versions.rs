//! Model versions persist in SQLite and reload exactly.

use nalgebra::{Matrix2, Matrix3, Vector2};
use tubedock::engine::geometry::tubesheet::{
    HoleEstimate, HoleUpdate, ModelChange, PlaneEstimate, TubesheetModel,
};
use tubedock::engine::geometry::{HoleId, HoleStatus, Scenario};
use tubedock::store::{Store, models};

#[test]
fn versions_are_stored_listed_and_reloaded() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("t.db")).unwrap();
    let s = Scenario::mockup();
    let sigma = s.prior_hole_sigma_m;
    let v1 = s.nominal_model();
    let plane = PlaneEstimate {
        height_m: 1.2031,
        roll_rad: 0.011,
        pitch_rad: -0.007,
        covariance: Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-8, 4e-8, 4e-8)),
    };
    let c2 = ModelChange::Plane {
        plane,
        source: "job 1, 12 triad readings".into(),
    };
    let v2 = v1.apply(&c2);
    let c3 = ModelChange::Holes {
        updates: vec![HoleUpdate {
            hole: HoleId::new(8, 45),
            estimate: HoleEstimate {
                offset_m: Vector2::new(4.2e-4, -1.1e-4),
                covariance: Matrix2::identity() * 2.5e-11,
                status: HoleStatus::Open,
            },
        }],
        source: "job 1, image 3".into(),
    };
    let v3 = v2.apply(&c3);
    store
        .with_conn(|c| {
            models::insert(c, &v1, &ModelChange::Nominal, sigma)?;
            models::insert(c, &v2, &c2, sigma)?;
            models::insert(c, &v3, &c3, sigma)
        })
        .unwrap();
    // A version number cannot be written twice, and history cannot skip a parent.
    assert!(
        store
            .with_conn(|c| models::insert(c, &v3, &c3, sigma))
            .is_err()
    );
    let mut orphan = v3.apply(&c3);
    orphan.version = 9;
    assert!(
        store
            .with_conn(|c| models::insert(c, &orphan, &c3, sigma))
            .is_err()
    );

    let rows = store.with_conn(|c| models::list(c, None, 10)).unwrap();
    assert_eq!(
        rows.iter().map(|r| r.version).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    assert_eq!(rows[1].change, "plane");
    assert_eq!(rows[2].source.as_deref(), Some("job 1, image 3"));
    assert_eq!(rows[1].details["plane"]["height_m"], 1.2031);
    assert_eq!(store.with_conn(models::latest).unwrap(), Some(3));

    for (v, expected) in [(1, &v1), (2, &v2), (3, &v3)] {
        let snap = store.with_conn(|c| models::load(c, v)).unwrap().unwrap();
        let back = TubesheetModel::from_snapshot(s.grid.clone(), s.placement.clone(), &snap);
        assert_eq!(&back, expected, "version {v} reloads exactly");
    }
    assert!(store.with_conn(|c| models::load(c, 99)).unwrap().is_none());
}
