// Builds the viewer into dist/: index.html, viewer/app.js and viewer/app.css (with source
// maps), and Swagger UI's bundle and stylesheet into dist/docs/. `service/routes/viewer.py`
// serves dist/ at / and /viewer/, `service/routes/docs.py` dist/docs/ at /docs/static/.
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
// The API's docs page (service/routes/docs.py) serves Swagger UI from here, not a CDN.
const swagger = join(here, "node_modules", "swagger-ui-dist");
await mkdir(join(out, "docs"), { recursive: true });
for (const [from, to] of [
  ["swagger-ui-bundle.js", "swagger-ui-bundle.js"],
  ["swagger-ui.css", "swagger-ui.css"],
  ["LICENSE", "LICENSE.txt"],
]) {
  await copyFile(join(swagger, from), join(out, "docs", to));
}
console.log(`viewer built in ${out}`);
