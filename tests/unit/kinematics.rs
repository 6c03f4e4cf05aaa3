//! Puma 560 forward kinematics and Jacobian against roboticstoolbox-python.

use serde::Deserialize;
use vservo_sim::Puma560;

#[derive(Deserialize)]
struct Reference {
    dh: Vec<Link>,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Link {
    d: f64,
    a: f64,
    alpha: f64,
    offset: f64,
    qlim: [f64; 2],
}

#[derive(Deserialize)]
struct Case {
    name: String,
    q: [f64; 6],
    fkine: [[f64; 4]; 4],
    jacob0: [[f64; 6]; 6],
}

fn reference() -> Reference {
    let text = std::fs::read_to_string(crate::repo().join("tests/data/puma560_rtb.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn dh_table_is_roboticstoolbox_puma560() {
    let r = reference();
    let arm = Puma560::nominal();
    for (mine, theirs) in arm.links.iter().zip(&r.dh) {
        assert!((mine.d - theirs.d).abs() < 1e-12);
        assert!((mine.a - theirs.a).abs() < 1e-12);
        assert!((mine.alpha - theirs.alpha).abs() < 1e-12);
        assert!((mine.offset - theirs.offset).abs() < 1e-12);
        assert!(
            (mine.qlim[0] - theirs.qlim[0]).abs() < 1e-12
                && (mine.qlim[1] - theirs.qlim[1]).abs() < 1e-12
        );
    }
}

#[test]
fn fk_and_jacobian_match_every_reference_case() {
    let r = reference();
    assert_eq!(r.cases.len(), 20);
    let arm = Puma560::nominal();
    for case in &r.cases {
        let t = arm.fk(&case.q).to_homogeneous();
        let (j, t_j) = arm.jacobian(&case.q);
        for row in 0..4 {
            for col in 0..4 {
                let want = case.fkine[row][col];
                assert!(
                    (t[(row, col)] - want).abs() < 1e-9,
                    "{}: T[{row}][{col}] = {} want {want}",
                    case.name,
                    t[(row, col)]
                );
                assert!((t_j.to_homogeneous()[(row, col)] - want).abs() < 1e-9);
            }
        }
        for row in 0..6 {
            for col in 0..6 {
                let want = case.jacob0[row][col];
                assert!(
                    (j[(row, col)] - want).abs() < 1e-9,
                    "{}: J[{row}][{col}] = {} want {want}",
                    case.name,
                    j[(row, col)]
                );
            }
        }
    }
}

#[test]
fn kin_fk_command_prints_the_nominal_transform() {
    let r = reference();
    let case = &r.cases[7];
    let args: Vec<String> = case.q.iter().map(|q| q.to_string()).collect();
    let mut argv = vec!["kin", "fk"];
    argv.extend(args.iter().map(String::as_str));
    let (ok, out, err) = crate::vservo(&argv);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    for row in 0..4 {
        for col in 0..4 {
            let got = doc["T"][row][col].as_f64().unwrap();
            assert!((got - case.fkine[row][col]).abs() < 1e-9);
        }
    }
}

#[test]
fn kin_fk_rejects_bad_input() {
    let (ok, _, err) = crate::vservo(&["kin", "fk", "0", "0", "0"]);
    assert!(!ok);
    assert!(err.contains("6") || err.contains("Q4"), "{err}");
    let (ok, _, err) = crate::vservo(&["kin", "fk", "0", "0", "0", "0", "0", "NaN"]);
    assert!(!ok);
    assert!(err.contains("finite"), "{err}");
}
