//! Circle Hough transform with gradient-direction voting (the report's section 6.2 "Locate
//! holes among the edge points"), in whatever 2-D working frame the caller uses (image pixels
//! or tubesheet-plane metres).
//!
//! Each edge point votes, for every radius of the known range, for the one centre lying that
//! radius away against its gradient (holes are darker than the plate, so the gradient points
//! out of the hole). This is the report's voting scheme restricted by the gradient direction
//! (D. H. Ballard, "Generalizing the Hough transform to detect arbitrary shapes", Pattern
//! Recognition 13(2), 1981), which cuts the votes per point from a full circle to a segment.

/// An edge point in the working frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct WorkPoint {
    /// Position, working units.
    pub x: f64,
    /// Position, working units.
    pub y: f64,
    /// Unit gradient direction (hole → plate), working frame.
    pub nx: f64,
    /// Unit gradient direction (hole → plate), working frame.
    pub ny: f64,
    /// Arc-length weight equalising the density of edge points along a curve (see
    /// `super::circle::density_weight`).
    pub weight: f64,
}

/// A Hough peak: a candidate centre and its (smoothed) vote count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Peak {
    pub x: f64,
    pub y: f64,
    pub votes: u32,
}

/// Votes and returns up to `max_peaks` peaks, strongest first, at least `min_votes` (5×5-cell
/// sums) and at least `min_separation` apart. `cell` is the accumulator cell size, working
/// units. Returns an empty list for no points.
#[allow(clippy::too_many_arguments)]
pub(crate) fn find_peaks(
    ws: &mut super::Workspace,
    points: &[WorkPoint],
    r_min: f64,
    r_max: f64,
    cell: f64,
    min_votes: u32,
    min_separation: f64,
    max_peaks: usize,
) -> Vec<Peak> {
    if points.is_empty() {
        return Vec::new();
    }
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in points {
        xmin = xmin.min(p.x);
        xmax = xmax.max(p.x);
        ymin = ymin.min(p.y);
        ymax = ymax.max(p.y);
    }
    let x0 = xmin - 3.0 * cell;
    let y0 = ymin - 3.0 * cell;
    let nx = ((xmax - xmin) / cell).ceil() as usize + 7;
    let ny = ((ymax - ymin) / cell).ceil() as usize + 7;
    let super::Workspace { acc, sum, .. } = ws;
    acc.clear();
    acc.resize(nx * ny, 0);
    let steps = ((r_max - r_min) / cell).ceil().max(0.0) as usize + 1;
    let inv = 1.0 / cell;
    for p in points {
        for s in 0..steps {
            let r = (r_min + s as f64 * cell).min(r_max);
            let cx = (p.x - r * p.nx - x0) * inv;
            let cy = (p.y - r * p.ny - y0) * inv;
            if cx < 0.0 || cy < 0.0 {
                continue;
            }
            let (ix, iy) = (cx as usize, cy as usize);
            if ix < nx && iy < ny {
                acc[iy * nx + ix] += 1;
            }
        }
    }
    // 5×5 box sums: a frayed rim tilts its normals by up to ~10°, which spreads the votes
    // of a 68 px hole over ±10 px around its centre; a 10 px window keeps the peak whole.
    const B: usize = 2;
    sum.clear();
    sum.resize(nx * ny, 0);
    for iy in B..ny - B {
        for ix in B..nx - B {
            let mut s = 0;
            for dy in 0..=2 * B {
                let row = (iy + dy - B) * nx + ix - B;
                s += acc[row..row + 2 * B + 1].iter().sum::<u32>();
            }
            sum[iy * nx + ix] = s;
        }
    }
    let mut cands: Vec<(u32, usize, usize)> = Vec::new();
    for iy in B..ny - B {
        for ix in B..nx - B {
            let v = sum[iy * nx + ix];
            if v < min_votes.max(1) {
                continue;
            }
            let mut is_max = true;
            'n: for dy in [-1isize, 0, 1] {
                for dx in [-1isize, 0, 1] {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let j = (iy as isize + dy) as usize * nx + (ix as isize + dx) as usize;
                    // Ties: the first in raster order wins.
                    let later = dy > 0 || (dy == 0 && dx > 0);
                    if sum[j] > v || (sum[j] == v && !later) {
                        is_max = false;
                        break 'n;
                    }
                }
            }
            if is_max {
                cands.push((v, ix, iy));
            }
        }
    }
    // Strongest first; ties by position for determinism.
    cands.sort_by(|a, b| b.0.cmp(&a.0).then(a.2.cmp(&b.2)).then(a.1.cmp(&b.1)));
    let mut peaks: Vec<Peak> = Vec::new();
    for (v, ix, iy) in cands {
        // Vote-weighted centroid of the 5×5 block; cell k covers [k, k+1)·cell.
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for dy in 0..=2 * B {
            for dx in 0..=2 * B {
                let (jx, jy) = (ix + dx - B, iy + dy - B);
                let a = acc[jy * nx + jx] as f64;
                sx += a * jx as f64;
                sy += a * jy as f64;
                sw += a;
            }
        }
        let x = x0 + (sx / sw + 0.5) * cell;
        let y = y0 + (sy / sw + 0.5) * cell;
        if peaks
            .iter()
            .any(|q| (q.x - x).hypot(q.y - y) < min_separation)
        {
            continue;
        }
        peaks.push(Peak { x, y, votes: v });
        if peaks.len() >= max_peaks {
            break;
        }
    }
    peaks
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on an ideal circle with exact outward normals.
    fn ring(cx: f64, cy: f64, r: f64, n: usize) -> Vec<WorkPoint> {
        (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                WorkPoint {
                    x: cx + r * a.cos(),
                    y: cy + r * a.sin(),
                    nx: a.cos(),
                    ny: a.sin(),
                    weight: 1.0,
                }
            })
            .collect()
    }

    #[test]
    fn peak_at_true_centre_of_two_circles() {
        let mut pts = ring(100.3, 120.7, 60.0, 380);
        pts.extend(ring(330.8, 118.2, 66.0, 410));
        let peaks = find_peaks(
            &mut super::super::Workspace::default(),
            &pts,
            45.0,
            95.0,
            2.0,
            50,
            45.0,
            10,
        );
        assert_eq!(peaks.len(), 2, "{peaks:?}");
        let mut found = [false; 2];
        for p in &peaks {
            for (k, (cx, cy)) in [(100.3, 120.7), (330.8, 118.2)].iter().enumerate() {
                if (p.x - cx).hypot(p.y - cy) < 1.0 {
                    found[k] = true;
                }
            }
        }
        assert_eq!(found, [true, true], "{peaks:?}");
    }

    #[test]
    fn no_points_no_peaks() {
        assert!(
            find_peaks(
                &mut super::super::Workspace::default(),
                &[],
                45.0,
                95.0,
                2.0,
                10,
                45.0,
                10
            )
            .is_empty()
        );
    }
}
