//! `capsule flow` and `capsule vessels`: the vision kernels on image files, called the way
//! OpenCV's `calcOpticalFlowFarneback` and scikit-image's `filters.frangi` are.

use std::path::PathBuf;

use anyhow::{Context as _, bail};
use capsule_vision::{
    Farneback, FarnebackParams, FlowField, FrangiParams, Plane, decode, encoded_dimensions, frangi, mean_endpoint_error,
};
use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Preset {
    /// `cv::FarnebackOpticalFlow::create()`: levels 5, winsize 13, iterations 10, poly_n 5,
    /// poly_sigma 1.1.
    Opencv,
    /// OpenCV's tutorial call: levels 3, winsize 15, iterations 3, poly_n 5, poly_sigma 1.2.
    Tutorial,
}

#[derive(Debug, Args)]
pub struct FlowArgs {
    /// First image (PNG or JPEG; colour is converted to grey with BT.601 weights).
    first: PathBuf,
    /// Second image, same size.
    second: PathBuf,
    /// Write the flow (first -> second) as a Middlebury `.flo` file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the mean end-point error against this ground-truth `.flo` (unknown pixels skipped).
    #[arg(long)]
    epe: Option<PathBuf>,
    /// Parameter preset; the options below override single parameters.
    #[arg(long, value_enum, default_value_t = Preset::Opencv)]
    preset: Preset,
    /// Scale between pyramid levels, in (0, 1).
    #[arg(long)]
    pyr_scale: Option<f64>,
    /// Pyramid levels above full resolution.
    #[arg(long)]
    levels: Option<usize>,
    /// Averaging window size, pixels.
    #[arg(long)]
    winsize: Option<usize>,
    /// Iterations per pyramid level.
    #[arg(long)]
    iterations: Option<usize>,
    /// Polynomial-expansion neighbourhood: 5 or 7.
    #[arg(long)]
    poly_n: Option<usize>,
    /// Standard deviation of the expansion's Gaussian, pixels.
    #[arg(long)]
    poly_sigma: Option<f64>,
    /// Gaussian averaging window instead of a box (OPTFLOW_FARNEBACK_GAUSSIAN).
    #[arg(long)]
    gaussian: bool,
}

#[derive(Debug, Args)]
pub struct VesselsArgs {
    /// Input image (PNG or JPEG; colour is converted to grey), scaled to [0, 1] as
    /// scikit-image is given `uint8 / 255`.
    image: PathBuf,
    /// Output vesselness map, float32 `.npy`, same shape as the image.
    #[arg(long)]
    out: PathBuf,
    /// Gaussian scales, pixels, in order.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    sigmas: Vec<f64>,
    #[arg(long, default_value_t = 0.5)]
    alpha: f64,
    #[arg(long, default_value_t = 0.5)]
    beta: f64,
    /// Structure sensitivity; default: half the maximum Hessian norm at the first scale, as
    /// scikit-image's `gamma=None`.
    #[arg(long)]
    gamma: Option<f64>,
    /// Detect bright ridges on a dark background (scikit-image's `black_ridges=False`).
    #[arg(long)]
    bright_ridges: bool,
}

/// Largest image the commands decode, pixels (64 MP): bounds memory (Farneback keeps several
/// f32 planes and pyramids per image) whatever the file claims.
const MAX_PIXELS: usize = 64 << 20;
/// Largest image file read, bytes.
const MAX_FILE_BYTES: u64 = 512 << 20;

fn load(path: &PathBuf) -> anyhow::Result<Plane> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| std::io::Read::read_to_end(&mut std::io::Read::take(f, MAX_FILE_BYTES + 1), &mut bytes))
        .with_context(|| format!("cannot read {}", path.display()))?;
    if bytes.len() as u64 > MAX_FILE_BYTES {
        bail!("{}: larger than {MAX_FILE_BYTES} bytes", path.display());
    }
    let (w, h) = encoded_dimensions(&bytes).with_context(|| format!("cannot decode {}", path.display()))?;
    if w.saturating_mul(h) > MAX_PIXELS {
        bail!("{}: {w}x{h} is larger than the {MAX_PIXELS} pixels these commands accept", path.display());
    }
    decode(&bytes).with_context(|| format!("cannot decode {}", path.display()))
}

pub fn flow(args: FlowArgs) -> anyhow::Result<()> {
    if args.out.is_none() && args.epe.is_none() {
        bail!("nothing to do: give --out FILE.flo, --epe GROUNDTRUTH.flo, or both");
    }
    let mut params = match args.preset {
        Preset::Opencv => FarnebackParams::OPENCV_DEFAULTS,
        Preset::Tutorial => FarnebackParams::TUTORIAL,
    };
    params.pyr_scale = args.pyr_scale.unwrap_or(params.pyr_scale);
    params.levels = args.levels.unwrap_or(params.levels);
    params.winsize = args.winsize.unwrap_or(params.winsize);
    params.iterations = args.iterations.unwrap_or(params.iterations);
    params.poly_n = args.poly_n.unwrap_or(params.poly_n);
    params.poly_sigma = args.poly_sigma.unwrap_or(params.poly_sigma);
    params.gaussian_window |= args.gaussian;
    let (a, b) = (load(&args.first)?, load(&args.second)?);
    let flow = Farneback::new(params)?.flow(&a, &b, None)?;
    if let Some(out) = &args.out {
        flow.write_flo(out).with_context(|| format!("cannot write {}", out.display()))?;
    }
    if let Some(gt) = &args.epe {
        let truth = FlowField::read_flo(gt).with_context(|| format!("cannot read {}", gt.display()))?;
        let (epe, pixels) = mean_endpoint_error(&flow, &truth)?;
        println!("mean end-point error: {epe:.4} px over {pixels} pixels");
    }
    Ok(())
}

pub fn vessels(args: VesselsArgs) -> anyhow::Result<()> {
    let image = load(&args.image)?.scaled(1.0 / 255.0);
    let params = FrangiParams {
        sigmas: args.sigmas,
        alpha: args.alpha,
        beta: args.beta,
        gamma: args.gamma,
        black_ridges: !args.bright_ridges,
        ..FrangiParams::default()
    };
    let map = frangi(&image, &params)?;
    capsule_vision::npy::write_npy(&args.out, &map).with_context(|| format!("cannot write {}", args.out.display()))?;
    Ok(())
}
