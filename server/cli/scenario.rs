//! `tubedock scenario show` and `tubedock sim render`.

use std::path::PathBuf;

use anyhow::Context;
use serde_json::json;

use tubedock::engine::geometry::poses::flange_for_camera_under;
use tubedock::setup::load_cell;
use tubedock::sim::render::CameraRenderer;
use tubedock::sim::world::TrueWorld;

#[derive(Debug, clap::Args)]
pub struct ShowArgs {
    /// Scenario TOML file [default: the built-in mock-up of the source report].
    pub file: Option<PathBuf>,
    /// Print one JSON document instead of text.
    #[arg(long)]
    pub json: bool,
    /// Print the viewer's scene document (nominal model, arm at home) instead of the summary.
    #[arg(long)]
    pub scene: bool,
}

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Scenario TOML file [default: the built-in mock-up].
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Seed of the true world (and of the image noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Arm joints in degrees, j1,...,j6 [default: the camera under the default docking site's
    /// first hole at the scenario's camera standoff, solved by inverse kinematics].
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub joints: Option<Vec<f64>>,
    /// Output image (PNG).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the true pixel centre and radius of every hole in view as JSON.
    #[arg(long, value_name = "FILE")]
    pub truth_json: Option<PathBuf>,
}

pub fn show(args: ShowArgs) -> anyhow::Result<()> {
    let cell = load_cell(args.file.as_deref())?;
    let s = &cell.scenario;
    if args.scene {
        let doc = tubedock::protocol::scene::Scene::of(
            s,
            &cell.arm,
            &s.nominal_model(),
            &s.arm.home_rad,
            None,
        );
        println!("{}", serde_json::to_string(&doc)?);
        return Ok(());
    }
    let g = &s.grid;
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for id in g.holes() {
        let p = g.nominal(id).unwrap_or_default();
        xmin = xmin.min(p.x);
        xmax = xmax.max(p.x);
        ymin = ymin.min(p.y);
        ymax = ymax.max(p.y);
    }
    let mm = 1e3;
    let ee = &s.end_effector;
    let joints: Vec<_> = cell
        .arm
        .joints()
        .iter()
        .map(|j| {
            json!({"name": j.name, "lower_deg": j.lower_rad.to_degrees(), "upper_deg": j.upper_rad.to_degrees(),
                   "velocity_deg_s": j.velocity_rad_s.to_degrees()})
        })
        .collect();
    let doc = json!({
        "source": cell.source,
        "holes": g.hole_count(),
        "rows": g.rows, "cols": g.cols,
        "pitch_mm": g.spec.pitch_m * mm,
        "hole_diameter_mm": g.spec.hole_diameter_m * mm,
        "drilled_diameter_mm": g.spec.drilled_diameter_m * mm,
        "drilled_holes": g.spec.drilled_holes.iter().map(|h| h.to_string()).collect::<Vec<_>>(),
        "bounds_mm": {"x": [xmin * mm, xmax * mm], "y": [ymin * mm, ymax * mm]},
        "reference_hole": s.placement.reference_hole.to_string(),
        "nominal_height_mm": s.nominal_height_m * mm,
        "docking_site": s.docking.site.iter().map(|h| h.to_string()).collect::<Vec<_>>(),
        "pegs_mm": ee.pegs.iter().map(|p| [p.x * mm, p.y * mm]).collect::<Vec<_>>(),
        "peg": {"length_mm": ee.peg.length_m * mm, "max_diameter_mm": ee.peg.max_radius_m * 2.0 * mm,
                "tip_diameter_mm": ee.peg.tip_radius_m * 2.0 * mm},
        "range_sensors_mm": ee.range_sensors.iter().map(|p| [p.x * mm, p.y * mm]).collect::<Vec<_>>(),
        "arm": {"urdf": s.arm.urdf, "tip_link": s.arm.tip_link, "joints": joints},
        "obstacles": s.environment.obstacles.iter().map(|o| o.name.clone()).collect::<Vec<_>>(),
    });
    if args.json {
        println!("{doc}");
        return Ok(());
    }
    println!("scenario {}", cell.source);
    println!(
        "  tubesheet: {} holes in {} rows x {} columns, pitch {:.2} mm, holes {:.2} mm (drilled {:.4} mm: {})",
        g.hole_count(),
        g.rows,
        g.cols,
        g.spec.pitch_m * mm,
        g.spec.hole_diameter_m * mm,
        g.spec.drilled_diameter_m * mm,
        g.spec
            .drilled_holes
            .iter()
            .map(|h| h.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "  bounds: x {:.1}..{:.1} mm, y {:.1}..{:.1} mm; face {:.1} mm above the base at {}",
        xmin * mm,
        xmax * mm,
        ymin * mm,
        ymax * mm,
        s.nominal_height_m * mm,
        s.placement.reference_hole
    );
    println!(
        "  docking site: {}",
        s.docking
            .site
            .iter()
            .map(|h| h.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "  pegs (plate frame, mm): {}",
        ee.pegs
            .iter()
            .map(|p| format!("({:.1}, {:.1})", p.x * mm, p.y * mm))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "  range sensors (plate frame, mm): {}",
        ee.range_sensors
            .iter()
            .map(|p| format!("({:.1}, {:.1})", p.x * mm, p.y * mm))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!("  arm: {} (tip {})", s.arm.urdf, s.arm.tip_link);
    for j in cell.arm.joints() {
        println!(
            "    {:<10} {:>8.1} .. {:>7.1} deg, {:>6.1} deg/s",
            j.name,
            j.lower_rad.to_degrees(),
            j.upper_rad.to_degrees(),
            j.velocity_rad_s.to_degrees()
        );
    }
    Ok(())
}

pub fn render(args: RenderArgs) -> anyhow::Result<()> {
    let cell = load_cell(args.scenario.as_deref())?;
    let s = &cell.scenario;
    let joints = match &args.joints {
        Some(v) => {
            if v.len() != 6 {
                anyhow::bail!(
                    "--joints takes 6 comma-separated angles in degrees (got {})",
                    v.len()
                );
            }
            let mut q = [0.0; 6];
            for (i, d) in v.iter().enumerate() {
                if !d.is_finite() {
                    anyhow::bail!("--joints: j{} is not a number ({d})", i + 1);
                }
                q[i] = d.to_radians();
            }
            for (j, joint) in cell.arm.joints().iter().enumerate() {
                if q[j] < joint.lower_rad || q[j] > joint.upper_rad {
                    anyhow::bail!(
                        "--joints: {} = {} deg is outside its limits {:.1}..{:.1} deg",
                        joint.name,
                        v[j],
                        joint.lower_rad.to_degrees(),
                        joint.upper_rad.to_degrees()
                    );
                }
            }
            q
        }
        None => {
            let model = s.nominal_model();
            let hole = s.docking.site[0];
            let target = flange_for_camera_under(
                &model,
                &s.end_effector,
                hole,
                s.docking.camera_standoff_m,
                0.0,
            )
            .context("the default docking site is not on the sheet")?;
            cell.arm
                .inverse_nearest(&target, &s.arm.home_rad)
                .map_err(|e| anyhow::anyhow!("cannot put the camera under {hole}: {e}"))?
                .with_context(|| format!("the arm cannot reach the camera pose under {hole}"))?
        }
    };
    let world = TrueWorld::draw(
        cell.scenario.clone(),
        &cell.truth,
        &cell.arm,
        args.seed,
        None,
    )?;
    let renderer = CameraRenderer::new(
        world.holes.clone(),
        world.face,
        world.lighting,
        tubedock::sim::render::Materials::default(),
    )?;
    let pose = world.tubesheet_from_camera(&joints);
    let frame = renderer.render(&world.camera, &pose, args.seed)?;
    let img = image::GrayImage::from_raw(frame.width, frame.height, frame.pixels.clone())
        .context("frame size does not match its pixels")?;
    img.save_with_format(&args.out, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let holes: Vec<_> = frame
        .truth
        .iter()
        .map(|h| json!({"row": h.row, "col": h.col, "x": h.x_px, "y": h.y_px, "r": h.r_px, "partial": h.partial}))
        .collect();
    if let Some(path) = &args.truth_json {
        let doc = json!({
            "holes": holes,
            "seed": args.seed,
            "joints_deg": joints.iter().map(|q| q.to_degrees()).collect::<Vec<_>>(),
            "image_size": [frame.width, frame.height],
            "camera_in_tubesheet_mm": (pose.translation.vector * 1e3).as_slice(),
            "true_height_mm": world.height_m * 1e3,
            "camera_axis_in_tubesheet": (pose.rotation * nalgebra::Vector3::z()).as_slice(),
        });
        std::fs::write(path, doc.to_string() + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    println!(
        "rendered {}x{} view ({} holes in view) to {}",
        frame.width,
        frame.height,
        holes.len(),
        args.out.display()
    );
    Ok(())
}
