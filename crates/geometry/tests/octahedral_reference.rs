//! Compares the octahedral group and E2PN tables entry for entry with the dump of the official code
//! (`../shared/reference/octahedral_tables.txt`, reference §3.1-3.3). Skips when ../shared is absent.

use std::collections::BTreeMap;
use std::path::PathBuf;

use se3et_geometry::groups::e2pn::OctahedralE2pnTables;

/// `<workspace>/../shared`, or `$SE3ET_SHARED`, if it exists.
fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("SE3ET_SHARED") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    };
    dir.is_dir().then_some(dir)
}

/// The numbers of each section of the dump, keyed by the section's header line; one `Vec<f64>` per data line.
fn parse_sections(text: &str) -> BTreeMap<String, Vec<Vec<f64>>> {
    let mut sections: BTreeMap<String, Vec<Vec<f64>>> = BTreeMap::new();
    let mut current = String::new();
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.is_empty() {
            continue;
        }
        if trimmed.chars().next().is_some_and(char::is_alphabetic) {
            current = trimmed.to_string();
            sections.entry(current.clone()).or_default();
            continue;
        }
        let numbers: Vec<f64> = trimmed
            // The dump has no exponents, so 'e' (as in "R@e_z=") is a separator.
            .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
            .filter(|s| s.chars().any(|c| c.is_ascii_digit()))
            .map(|s| {
                s.parse::<f64>()
                    .unwrap_or_else(|_| panic!("bad number {s:?} in line {line:?}"))
            })
            .collect();
        sections
            .get_mut(&current)
            .unwrap_or_else(|| panic!("data before any header: {line:?}"))
            .push(numbers);
    }
    sections
}

fn section<'a>(
    sections: &'a BTreeMap<String, Vec<Vec<f64>>>,
    prefix: &str,
    rows: usize,
) -> &'a [Vec<f64>] {
    let (_, data) = sections
        .iter()
        .find(|(k, _)| k.starts_with(prefix))
        .unwrap_or_else(|| panic!("section {prefix:?} missing from octahedral_tables.txt"));
    assert_eq!(data.len(), rows, "section {prefix:?} row count");
    data
}

fn as_index(x: f64) -> usize {
    assert!(x >= 0.0 && x.fract() == 0.0, "{x} is not an index");
    x as usize
}

#[test]
fn octahedral_tables_equal_the_official_dump_entry_for_entry() {
    let Some(shared) = shared_dir() else {
        eprintln!(
            "SKIPPED octahedral_tables_equal_the_official_dump_entry_for_entry: ../shared not found (needs \
             reference/octahedral_tables.txt)"
        );
        return;
    };
    let path = shared.join("reference/octahedral_tables.txt");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let sections = parse_sections(&text);
    let t = OctahedralE2pnTables::new();
    let g = &t.group;

    for (a, row) in section(&sections, "octa vertices", 6).iter().enumerate() {
        assert_eq!(row.as_slice(), g.anchors[a].as_slice(), "vertex {a}");
    }
    // Printed with 4 decimals.
    for (f, row) in section(&sections, "face_normals", 8).iter().enumerate() {
        assert_eq!(row.len(), 3);
        for (x, y) in row.iter().zip(t.face_normals[f].iter()) {
            assert!((x - y).abs() < 1e-4, "face normal {f}");
        }
    }
    // "i [9 entries, row-major]": exact signed permutation entries (-0. parses as 0).
    for (i, row) in section(&sections, "vRs_octa", 24).iter().enumerate() {
        assert_eq!(as_index(row[0]), i);
        let m = g.rotations[i].matrix();
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(row[1 + 3 * r + c], m[(r, c)], "vRs[{i}] entry ({r},{c})");
            }
        }
    }
    // "a [S_a row-major] R@e_z= [v_a]".
    for (a, row) in section(&sections, "anchors (6)", 6).iter().enumerate() {
        assert_eq!(as_index(row[0]), a);
        let m = g.rotations[g.section(a)].matrix();
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(row[1 + 3 * r + c], m[(r, c)], "S_{a} entry ({r},{c})");
            }
        }
        assert_eq!(&row[10..13], g.anchors[a].as_slice(), "S_{a} e_z");
    }
    for (q, row) in section(&sections, "quotient anchors", 4).iter().enumerate() {
        let m = g.rotations[q].matrix();
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(
                    row[1 + 3 * r + c],
                    m[(r, c)],
                    "C4 element {q} entry ({r},{c})"
                );
            }
        }
    }
    let kernel = t.kernel_points(1.0);
    for (k, row) in section(&sections, "kernel points for radius=1", 15)
        .iter()
        .enumerate()
    {
        assert_eq!(row.len(), 3);
        for (x, y) in row.iter().zip(kernel[k].iter()) {
            assert!((x - y).abs() < 1e-4, "kernel point {k}");
        }
    }
    let k_real = sections
        .keys()
        .find(|k| k.starts_with("K_real"))
        .expect("K_real line");
    assert_eq!(k_real.as_str(), format!("K_real {}", t.num_kernel_orbits));

    let check_table = |prefix: &str, rows: usize, ours: &dyn Fn(usize, usize) -> usize| {
        for (i, row) in section(&sections, prefix, rows).iter().enumerate() {
            let expected: Vec<usize> = row.iter().map(|&x| as_index(x)).collect();
            let got: Vec<usize> = (0..expected.len()).map(|j| ours(i, j)).collect();
            assert_eq!(got, expected, "{prefix} row {i}");
        }
    };
    check_table("kidx_rot", 15, &|k, r| t.kidx_rot[k][r]);
    check_table("ridx_rot", 6, &|a, r| t.ridx_rot[a][r]);
    let ori = t.trace_idx_ori();
    let rot = t.trace_idx_rot();
    check_table("trace_idx_ori", 24, &|i, a| ori[i][a]);
    check_table("trace_idx_rot", 24, &|i, a| rot[i][a]);
}
