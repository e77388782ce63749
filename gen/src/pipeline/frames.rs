//! One frame of one camera through the Mitsuba worker: the request, the images read back,
//! post-processed for its weather and written atomically (RGB, depth, AOVs).

use super::*;

pub(super) struct Renderer<'a> {
    pub(super) worker: &'a mut Worker,
    pub(super) plan: &'a Plan,
    pub(super) scene: &'a LoadedScene,
    pub(super) layout: &'a Layout,
    pub(super) tmp_dir: &'a Path,
    pub(super) mitsuba_s: f64,
    pub(super) load_s: f64,
    pub(super) loop_s: f64,
}

impl Renderer<'_> {
    pub(super) fn what(&self, job: &Job) -> String {
        format!(
            "rendering {} camera {} frame {}",
            self.plan.sequences[job.seq].info.name, self.plan.rig.cameras[job.cam].name, job.frame
        )
    }

    pub(super) fn seed(&self, job: &Job, salt: &str) -> u64 {
        image_seed(self.scene, self.plan, job.seq, job.cam, job.frame, salt)
    }

    /// Renders `jobs` keeping two requests in flight, so relockit's post-processing and PNG
    /// writing overlap with Mitsuba's rendering of the next image.
    pub(super) fn render_all(
        &mut self,
        jobs: &[Job],
        progress: &relockit_core::progress::Progress,
    ) -> Result<()> {
        let mut loaded: Option<String> = None;
        let mut inflight: VecDeque<(Job, RenderRequest)> = VecDeque::new();
        let mut t_loop = Instant::now();
        for (k, job) in jobs.iter().enumerate() {
            let seq = &self.plan.sequences[job.seq];
            if loaded.as_deref() != Some(seq.info.weather.as_str()) {
                while let Some((j, r)) = inflight.pop_front() {
                    self.finish_job(&j, &r)?;
                    progress.inc();
                }
                self.loop_s += t_loop.elapsed().as_secs_f64();
                let t = Instant::now();
                let dict = scene_dict(
                    &self.plan.town,
                    &std::path::absolute(self.layout.meshes_dir())
                        .map_err(|e| relockit_core::Error::io(self.layout.meshes_dir(), e))?,
                    &std::path::absolute(self.layout.textures_dir())
                        .map_err(|e| relockit_core::Error::io(self.layout.textures_dir(), e))?,
                    &seq.info.weather,
                    &seq.weather,
                    &self.scene.config.render,
                );
                self.worker.load(
                    &dict,
                    &format!("loading the scene for weather {}", seq.info.weather),
                )?;
                self.load_s += t.elapsed().as_secs_f64();
                t_loop = Instant::now();
                loaded = Some(seq.info.weather.clone());
            }
            let cam = &self.plan.rig.cameras[job.cam];
            let world_from_cam = seq.poses[job.frame] * cam.vehicle_from_cam;
            let req = RenderRequest {
                to_world: mitsuba_to_world(&world_from_cam),
                spp: self.scene.config.render.spp,
                seed: (self.seed(job, "mitsuba") & 0x7fff_ffff) as u32,
                max_depth_m: self.scene.config.render.max_depth_m,
                denoise: self
                    .scene
                    .config
                    .render
                    .denoise
                    .then_some(self.scene.config.render.denoise_quality),
                path: None,
                rgb_out: std::path::absolute(self.tmp_dir.join(format!("job-{k}.rgb.f32")))
                    .unwrap_or_default(),
                depth_out: std::path::absolute(self.tmp_dir.join(format!("job-{k}.depth.f32")))
                    .unwrap_or_default(),
            };
            self.worker.send_render(&req, &self.what(job))?;
            inflight.push_back((*job, req));
            if inflight.len() >= 2
                && let Some((j, r)) = inflight.pop_front()
            {
                self.finish_job(&j, &r)?;
                progress.inc();
            }
        }
        while let Some((j, r)) = inflight.pop_front() {
            self.finish_job(&j, &r)?;
            progress.inc();
        }
        self.loop_s += t_loop.elapsed().as_secs_f64();
        Ok(())
    }

    /// Waits for the render of `job`, post-processes it and writes RGB then depth atomically.
    pub(super) fn finish_job(&mut self, job: &Job, req: &RenderRequest) -> Result<()> {
        self.mitsuba_s += self.worker.recv_render(&self.what(job))?;
        let seq = &self.plan.sequences[job.seq];
        let cam = &self.plan.rig.cameras[job.cam];
        let k = cam.intrinsics;
        let n = (k.width * k.height) as usize;
        let rgb = read_f32(&req.rgb_out, 3 * n)?;
        let depth = read_f32(&req.depth_out, n)?;
        let _ = std::fs::remove_file(&req.rgb_out);
        let _ = std::fs::remove_file(&req.depth_out);
        let img = crate::postprocess::finish_image(
            &rgb,
            &depth,
            &k,
            &seq.weather,
            self.seed(job, "post"),
        );
        write_rgb_png(&self.layout.rgb(&seq.info.name, &cam.name, job.frame), &img)?;
        let depth = DepthMap {
            width: k.width,
            height: k.height,
            data: depth,
        };
        write_depth_png(
            &self.layout.depth(&seq.info.name, &cam.name, job.frame),
            &depth,
            self.scene.config.render.depth_scale,
        )?;
        Ok(())
    }
}

/// Reads `n` little-endian f32 values the worker wrote.
pub(crate) fn read_f32(path: &Path, n: usize) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).map_err(|e| relockit_core::Error::io(path, e))?;
    if bytes.len() != 4 * n {
        return Err(GenError::Worker(format!(
            "{}: the worker wrote {} bytes, expected {}",
            path.display(),
            bytes.len(),
            4 * n
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}
