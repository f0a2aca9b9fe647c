// Builds the viewer into dist/: index.html, viewer/app.js and viewer/app.css (with source
// maps). `service/routes/viewer.py` serves dist/ at / and /viewer/.
import { copyFile, mkdir, rm } from "node:fs/promises";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

import { build } from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const out = join(here, "dist");

await rm(out, { recursive: true, force: true });
await mkdir(join(out, "viewer"), { recursive: true });
await build({
  entryPoints: { app: join(here, "src", "main.ts") },
  outdir: join(out, "viewer"),
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  sourcemap: "linked",
  legalComments: "linked",
  logLevel: "warning",
});
await copyFile(join(here, "index.html"), join(out, "index.html"));
console.log(`viewer built in ${out}`);
