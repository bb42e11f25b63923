// Builds the viewer into ../static, which is committed and embedded in the server binary.
// Relative asset paths (base './'), no source maps, content-hashed names: two builds of the
// same sources give the same bytes (web/test.sh checks that the committed build matches).
import { defineConfig } from 'vite';

export default defineConfig({
  base: './',
  build: {
    outDir: '../static',
    emptyOutDir: true,
    sourcemap: false,
    target: 'es2022',
    chunkSizeWarningLimit: 2000,
    reportCompressedSize: false,
    modulePreload: { polyfill: false },
  },
});
